//! Tensor files: named tensors plus string metadata in the safetensors format, written
//! atomically (temporary file, fsync, rename, fsync of the folder) so that a crash mid-write
//! leaves the previous file whole.

use std::borrow::Cow;
use std::collections::{BTreeMap, HashMap};
use std::fs;
use std::path::{Path, PathBuf};

use safetensors::tensor::{Dtype, SafeTensors, View};

use policy::TensorFileError;

use crate::run_folder::{RunFolderError, write_atomically};
use tch::{Device, Kind, Tensor};

/// What can go wrong with a checkpoint or policy file: reading it (the tensor-file errors
/// `policy` reads policies with) or writing it.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error(transparent)]
    File(#[from] TensorFileError),
    #[error(transparent)]
    Write(#[from] RunFolderError),
    #[error(
        "the networks diverged: {0} is not finite at update {1}; nothing of it was saved or \
         published (the last checkpoint is still there to resume from)"
    )]
    Diverged(String, u64),
}

/// Saved state (of networks, optimisers or the memory) that does not fit what loads it: the
/// first tensor missing or of another shape.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct StateError(pub String);

impl From<String> for StateError {
    fn from(reason: String) -> Self {
        Self(reason)
    }
}

impl From<&str> for StateError {
    fn from(reason: &str) -> Self {
        Self(reason.into())
    }
}

/// A tensor's bytes, as safetensors writes them (little-endian, row-major).
struct Bytes {
    dtype: Dtype,
    shape: Vec<usize>,
    data: Vec<u8>,
}

impl View for &Bytes {
    fn dtype(&self) -> Dtype {
        self.dtype
    }
    fn shape(&self) -> &[usize] {
        &self.shape
    }
    fn data(&self) -> Cow<'_, [u8]> {
        Cow::Borrowed(&self.data)
    }
    fn data_len(&self) -> usize {
        self.data.len()
    }
}

fn to_bytes(tensor: &Tensor) -> Bytes {
    let tensor = tensor.detach().to_device(Device::Cpu).contiguous();
    let (dtype, kind) = match tensor.kind() {
        Kind::Int64 => (Dtype::I64, Kind::Int64),
        Kind::Double => (Dtype::F64, Kind::Double),
        Kind::Uint8 => (Dtype::U8, Kind::Uint8),
        _ => (Dtype::F32, Kind::Float),
    };
    let tensor = tensor.to_kind(kind);
    let numel = tensor.numel();
    let mut data = vec![0u8; numel * kind.elt_size_in_bytes()];
    tensor.copy_data_u8(&mut data, numel);
    Bytes {
        dtype,
        shape: tensor.size().iter().map(|&d| d as usize).collect(),
        data,
    }
}

/// Writes `tensors` and `metadata` to `path` atomically.
pub fn write(
    path: &Path,
    tensors: &[(String, Tensor)],
    metadata: BTreeMap<String, String>,
) -> Result<(), CheckpointError> {
    let bytes: Vec<(String, Bytes)> = tensors
        .iter()
        .map(|(name, tensor)| (name.clone(), to_bytes(tensor)))
        .collect();
    let metadata: HashMap<String, String> = metadata.into_iter().collect();
    let encoded = safetensors::serialize(
        bytes.iter().map(|(name, bytes)| (name.as_str(), bytes)),
        &Some(metadata),
    )
    .map_err(|error| TensorFileError::Corrupt {
        path: path.into(),
        reason: format!("cannot encode: {error}"),
    })?;
    Ok(write_atomically(path, &encoded)?)
}

/// The tensors and metadata of a file written by [`write`].
#[derive(Debug)]
pub struct TensorFile {
    pub path: PathBuf,
    pub tensors: HashMap<String, Tensor>,
    pub metadata: HashMap<String, String>,
}

impl TensorFile {
    pub fn read(path: &Path) -> Result<Self, CheckpointError> {
        let contents = fs::read(path).map_err(|source| TensorFileError::Io {
            path: path.into(),
            source,
        })?;
        let corrupt = |reason: String| TensorFileError::Corrupt {
            path: path.into(),
            reason,
        };
        let (_, header) =
            SafeTensors::read_metadata(&contents).map_err(|e| corrupt(format!("{e:?}")))?;
        let parsed = SafeTensors::deserialize(&contents).map_err(|e| corrupt(format!("{e:?}")))?;
        let tensors = parsed
            .tensors()
            .into_iter()
            .map(|(name, view)| {
                Tensor::try_from(view)
                    .map(|tensor| (name.clone(), tensor))
                    .map_err(|e| corrupt(format!("tensor {name}: {e}")))
            })
            .collect::<Result<_, _>>()?;
        Ok(Self {
            path: path.into(),
            tensors,
            metadata: header.metadata().clone().unwrap_or_default(),
        })
    }

    /// A metadata entry, or a clear error naming it.
    pub fn metadata(&self, key: &str) -> Result<&str, CheckpointError> {
        self.metadata
            .get(key)
            .map(String::as_str)
            .ok_or_else(|| self.mismatch(format!("no `{key}` entry: not written by rtrl")))
    }

    pub fn mismatch(&self, reason: String) -> CheckpointError {
        TensorFileError::Mismatch {
            path: self.path.clone(),
            reason,
        }
        .into()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_tensors_and_metadata() {
        let folder = std::env::temp_dir().join(format!("rtrl-tensorfile-{}", std::process::id()));
        let path = folder.join("x.safetensors");
        let weights = Tensor::from_slice(&[1.5f32, -2.0, 3.25, 0.0]).view([2, 2]);
        let steps = Tensor::from(7i64);
        let frame = Tensor::from_slice(&[0u8, 7, 255]);
        let metadata = BTreeMap::from([("rtrl".to_string(), "{\"a\":1}".to_string())]);
        write(
            &path,
            &[
                ("w".into(), weights.shallow_clone()),
                ("steps".into(), steps),
                ("frame".into(), frame),
            ],
            metadata,
        )
        .unwrap();
        let file = TensorFile::read(&path).unwrap();
        assert_eq!(file.metadata("rtrl").unwrap(), "{\"a\":1}");
        assert!(file.metadata("other").is_err());
        assert_eq!(file.tensors["w"].size(), [2, 2]);
        assert_eq!(
            Vec::<f32>::try_from(file.tensors["w"].flatten(0, -1)).unwrap(),
            [1.5, -2.0, 3.25, 0.0]
        );
        assert_eq!(file.tensors["steps"].int64_value(&[]), 7);
        let frame = &file.tensors["frame"];
        assert_eq!(frame.kind(), Kind::Uint8, "image bytes stay bytes");
        assert_eq!(Vec::<u8>::try_from(frame).unwrap(), [0, 7, 255]);
        let left: Vec<_> = fs::read_dir(&folder)
            .unwrap()
            .map(|entry| entry.unwrap().file_name())
            .collect();
        assert_eq!(left, ["x.safetensors"], "no temporary file is left");

        let contents = fs::read(&path).unwrap();
        fs::write(&path, &contents[..contents.len() / 2]).unwrap();
        let error = TensorFile::read(&path).unwrap_err().to_string();
        assert!(error.contains("truncated or corrupt"), "{error}");
        fs::remove_dir_all(folder).unwrap();
    }
}
