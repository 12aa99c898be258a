//! TensorBoard event files: a run folder's scalars as `tensorboard --logdir runs` (and wandb's
//! TensorBoard sync) read them while the run trains.
//!
//! An event file is a TFRecord stream of `tensorflow.Event` protos; each record is
//!
//! ```text
//! u64 length (little-endian) · u32 masked CRC-32C of the length · the Event · u32 masked CRC-32C of it
//! ```
//!
//! and the first Event carries `file_version = "brain.Event:2"`. Scalars are `Summary.Value`s
//! with a `simple_value`, the form every TensorBoard version reads. A session of a run (a
//! resume included) writes a file of its own; TensorBoard reads them all as one run.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use prost::Message;

/// The fields of tensorflow/core/util/event.proto and framework/summary.proto a scalar needs.
mod proto {
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Event {
        #[prost(double, tag = "1")]
        pub wall_time: f64,
        #[prost(int64, tag = "2")]
        pub step: i64,
        #[prost(string, optional, tag = "3")]
        pub file_version: Option<String>,
        #[prost(message, optional, tag = "5")]
        pub summary: Option<Summary>,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Summary {
        #[prost(message, repeated, tag = "1")]
        pub value: Vec<Value>,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Value {
        #[prost(string, tag = "1")]
        pub tag: String,
        #[prost(float, optional, tag = "2")]
        pub simple_value: Option<f32>,
    }
}

/// One session's event file in a run folder.
pub struct EventFile {
    path: PathBuf,
    file: BufWriter<File>,
    /// Scalars of the event being assembled, written as one Event by [`EventFile::end_step`].
    pending: Vec<proto::Value>,
}

impl EventFile {
    /// `dir/events.out.tfevents.<seconds>.rtrl.<pid>`, with its version record.
    pub fn create(dir: &Path) -> std::io::Result<Self> {
        let seconds = wall_time() as u64;
        let name = format!("events.out.tfevents.{seconds}.rtrl.{}", std::process::id());
        let path = dir.join(name);
        let mut events = Self {
            file: BufWriter::new(File::create(&path)?),
            path,
            pending: Vec::new(),
        };
        events.write(&proto::Event {
            wall_time: wall_time(),
            file_version: Some("brain.Event:2".into()),
            ..proto::Event::default()
        })?;
        events.flush()?;
        Ok(events)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Adds `tag = value` to the event [`EventFile::end_step`] writes; non-finite values are
    /// left out (TensorBoard draws them as gaps anyway).
    pub fn scalar(&mut self, tag: &str, value: f64) {
        if value.is_finite() {
            self.pending.push(proto::Value {
                tag: tag.into(),
                simple_value: Some(value as f32),
            });
        }
    }

    /// Writes the scalars added since the last call as one event at `step` (env steps).
    pub fn end_step(&mut self, step: u64) -> std::io::Result<()> {
        if self.pending.is_empty() {
            return Ok(());
        }
        let event = proto::Event {
            wall_time: wall_time(),
            step: step as i64,
            file_version: None,
            summary: Some(proto::Summary {
                value: std::mem::take(&mut self.pending),
            }),
        };
        self.write(&event)
    }

    pub fn flush(&mut self) -> std::io::Result<()> {
        self.file.flush()
    }

    fn write(&mut self, event: &proto::Event) -> std::io::Result<()> {
        let data = event.encode_to_vec();
        let length = (data.len() as u64).to_le_bytes();
        self.file.write_all(&length)?;
        self.file.write_all(&masked_crc(&length).to_le_bytes())?;
        self.file.write_all(&data)?;
        self.file.write_all(&masked_crc(&data).to_le_bytes())
    }
}

/// TFRecord's checksum: CRC-32C, rotated right by 15 bits plus a constant.
fn masked_crc(bytes: &[u8]) -> u32 {
    crc32c::crc32c(bytes)
        .rotate_right(15)
        .wrapping_add(0xa282_ead8)
}

fn wall_time() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |t| t.as_secs_f64())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The records read back as TFRecord's reader does: checksums, then the protos.
    fn read_events(path: &Path) -> Vec<proto::Event> {
        let bytes = std::fs::read(path).unwrap();
        let mut rest = &bytes[..];
        let mut events = Vec::new();
        while !rest.is_empty() {
            let (length, tail) = rest.split_at(8);
            assert_eq!(
                masked_crc(length),
                u32::from_le_bytes(tail[..4].try_into().unwrap())
            );
            let n = u64::from_le_bytes(length.try_into().unwrap()) as usize;
            let (data, tail) = tail[4..].split_at(n);
            assert_eq!(
                masked_crc(data),
                u32::from_le_bytes(tail[..4].try_into().unwrap())
            );
            events.push(proto::Event::decode(data).unwrap());
            rest = &tail[4..];
        }
        events
    }

    #[test]
    fn scalars_are_framed_and_checksummed_as_tfrecords() {
        let dir = tempfile::tempdir().unwrap();
        let mut events = EventFile::create(dir.path()).unwrap();
        events.scalar("episode/return", 12.5);
        events.scalar("episode/lap_time", f64::NAN);
        events.end_step(300).unwrap();
        events.end_step(400).unwrap();
        events.flush().unwrap();
        let read = read_events(events.path());
        assert_eq!(read.len(), 2, "{read:?}");
        assert_eq!(read[0].file_version.as_deref(), Some("brain.Event:2"));
        assert_eq!(read[1].step, 300);
        let values = &read[1].summary.as_ref().unwrap().value;
        assert_eq!(values.len(), 1, "the NaN is left out: {values:?}");
        assert_eq!(values[0].tag, "episode/return");
        assert_eq!(values[0].simple_value, Some(12.5));
    }

    #[test]
    fn the_checksum_is_tfrecords_masked_crc32c() {
        // CRC-32C("123456789") is the check value 0xe3069283 (RFC 3720, B.4); TFRecord's mask
        // rotates it right by 15 bits and adds 0xa282ead8: 0xc78ab0e5.
        assert_eq!(crc32c::crc32c(b"123456789"), 0xe306_9283);
        assert_eq!(masked_crc(b"123456789"), 0xc78a_b0e5);
    }
}
