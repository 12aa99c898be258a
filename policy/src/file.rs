//! Reading a policy file (`policy.safetensors` of a run folder): the actor's tensors and the
//! file's string metadata, every entry checked.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use safetensors::tensor::{Dtype, SafeTensors};

use crate::actor::{Policy, Weights};
use crate::shape::{POLICY_KEY, PolicyShape};

/// What can go wrong reading an rtrl tensor file (a policy, or a checkpoint in `learn`).
#[derive(Debug, thiserror::Error)]
pub enum TensorFileError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path} is not a readable rtrl tensor file ({reason}); it may be truncated or corrupt")]
    Corrupt { path: PathBuf, reason: String },
    #[error("{path} does not fit this run: {reason}")]
    Mismatch { path: PathBuf, reason: String },
}

/// A policy file: its actor and its metadata (the training config, among others).
#[derive(Debug)]
pub struct PolicyFile {
    pub path: PathBuf,
    pub policy: Policy,
    pub metadata: HashMap<String, String>,
}

impl PolicyFile {
    pub fn read(path: &Path) -> Result<Self, TensorFileError> {
        let contents = std::fs::read(path).map_err(|source| TensorFileError::Io {
            path: path.into(),
            source,
        })?;
        let corrupt = |reason: String| TensorFileError::Corrupt {
            path: path.into(),
            reason,
        };
        let mismatch = |reason: String| TensorFileError::Mismatch {
            path: path.into(),
            reason,
        };
        let (_, header) =
            SafeTensors::read_metadata(&contents).map_err(|e| corrupt(format!("{e:?}")))?;
        let metadata = header.metadata().clone().unwrap_or_default();
        let parsed = SafeTensors::deserialize(&contents).map_err(|e| corrupt(format!("{e:?}")))?;
        let mut weights = HashMap::new();
        for (name, view) in parsed.tensors() {
            if view.dtype() != Dtype::F32 {
                return Err(mismatch(format!(
                    "tensor {name} holds {:?}, a policy holds f32",
                    view.dtype()
                )));
            }
            let values = view
                .data()
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect();
            let shape = view.shape().to_vec();
            weights.insert(name, Weights { shape, values });
        }
        let shape_json = metadata
            .get(POLICY_KEY)
            .ok_or_else(|| mismatch(format!("no `{POLICY_KEY}` entry: not an rtrl policy")))?;
        let shape: PolicyShape = serde_json::from_str(shape_json)
            .map_err(|e| mismatch(format!("its `{POLICY_KEY}` entry does not parse: {e}")))?;
        let policy = Policy::from_weights(shape, &weights).map_err(|e| mismatch(e.0))?;
        Ok(Self {
            path: path.into(),
            policy,
            metadata,
        })
    }

    /// A metadata entry, or a clear error naming it.
    pub fn metadata(&self, key: &str) -> Result<&str, TensorFileError> {
        self.metadata
            .get(key)
            .map(String::as_str)
            .ok_or_else(|| TensorFileError::Mismatch {
                path: self.path.clone(),
                reason: format!("no `{key}` entry: not written by rtrl"),
            })
    }
}
