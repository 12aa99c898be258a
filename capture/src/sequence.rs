//! Recorded sequences: what the pipeline saw, frame by frame, to replay it offline.
//!
//! # Format (version 1)
//!
//! A folder holding:
//! - `sequence.json`: `{"format": "rtrl-sequence", "version": 1, "width": W, "height": H,
//!   "frames": N, "source": "…"}` (written last: a folder without it is not a sequence);
//! - `frames.jsonl`: one JSON object per frame, in order: `{"index": 0, "file":
//!   "000000.png", "time": 0.0, "telemetry": [11 floats] or null, "action": [gas, brake,
//!   steer] or null}` where `time` is seconds since the first frame's capture and
//!   `telemetry` is the plugin's 11 floats in protocol order;
//! - the frames as RGBA PNG files.
//!
//! A writer fills `NAME.partial/` and renames it to `NAME/` once every file is written and
//! synced, so a sequence on disk is always whole; an unfinished writer removes its partial
//! folder.

use std::fs::File;
use std::io::{BufRead, BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::{Frame, FrameError, FrameSource};

pub const FORMAT: &str = "rtrl-sequence";
pub const VERSION: u32 = 1;
const META_FILE: &str = "sequence.json";
const RECORDS_FILE: &str = "frames.jsonl";

#[derive(Debug, thiserror::Error)]
pub enum SequenceError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("{0} already exists: choose another folder or remove it")]
    Exists(String),
    #[error(
        "{0} is not a recorded sequence (no {META_FILE}; an interrupted recording leaves none)"
    )]
    NotASequence(String),
    #[error("{path}: {problem}")]
    Corrupt { path: String, problem: String },
    #[error(
        "frame {index} is {width}×{height}, the sequence is {expected_width}×{expected_height}"
    )]
    SizeChanged {
        index: usize,
        width: u32,
        height: u32,
        expected_width: u32,
        expected_height: u32,
    },
    #[error(transparent)]
    Frame(#[from] FrameError),
}

fn io_error(path: &Path) -> impl FnOnce(std::io::Error) -> SequenceError + '_ {
    move |source| SequenceError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// What `sequence.json` holds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SequenceMeta {
    pub format: String,
    pub version: u32,
    pub width: u32,
    pub height: u32,
    pub frames: usize,
    pub source: String,
}

/// One line of `frames.jsonl`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrameRecord {
    pub index: usize,
    pub file: String,
    /// Seconds since the first frame was captured.
    pub time: f64,
    pub telemetry: Option<[f32; 11]>,
    pub action: Option<[f32; 3]>,
}

/// Writes a sequence; nothing appears under the final name until [`Self::finish`].
pub struct SequenceWriter {
    destination: PathBuf,
    partial: PathBuf,
    source: String,
    records: Option<BufWriter<File>>,
    size: Option<(u32, u32)>,
    first_capture: Option<Instant>,
    count: usize,
}

impl SequenceWriter {
    pub fn create(destination: &Path, source: &str) -> Result<Self, SequenceError> {
        if destination.exists() {
            return Err(SequenceError::Exists(destination.display().to_string()));
        }
        let mut partial = destination.as_os_str().to_owned();
        partial.push(".partial");
        let partial = PathBuf::from(partial);
        if partial.exists() {
            std::fs::remove_dir_all(&partial).map_err(io_error(&partial))?;
        }
        std::fs::create_dir_all(&partial).map_err(io_error(&partial))?;
        let records_path = partial.join(RECORDS_FILE);
        let records = File::create(&records_path).map_err(io_error(&records_path))?;
        Ok(Self {
            destination: destination.to_owned(),
            partial,
            source: source.to_owned(),
            records: Some(BufWriter::new(records)),
            size: None,
            first_capture: None,
            count: 0,
        })
    }

    /// Appends a frame with what was known when it was captured.
    pub fn push(
        &mut self,
        frame: &Frame,
        telemetry: Option<[f32; 11]>,
        action: Option<[f32; 3]>,
    ) -> Result<(), SequenceError> {
        let (expected_width, expected_height) =
            *self.size.get_or_insert((frame.width(), frame.height()));
        if (frame.width(), frame.height()) != (expected_width, expected_height) {
            return Err(SequenceError::SizeChanged {
                index: self.count,
                width: frame.width(),
                height: frame.height(),
                expected_width,
                expected_height,
            });
        }
        let first = *self.first_capture.get_or_insert(frame.captured_at());
        let file = format!("{:06}.png", self.count);
        let path = self.partial.join(&file);
        frame.save_png(&path)?;
        let record = FrameRecord {
            index: self.count,
            file,
            time: frame
                .captured_at()
                .saturating_duration_since(first)
                .as_secs_f64(),
            telemetry,
            action,
        };
        let records = self.records.as_mut().expect("open until finish");
        let line = serde_json::to_string(&record).expect("records are plain data");
        writeln!(records, "{line}").map_err(io_error(&self.partial))?;
        self.count += 1;
        Ok(())
    }

    pub fn len(&self) -> usize {
        self.count
    }

    pub fn is_empty(&self) -> bool {
        self.count == 0
    }

    /// Writes `sequence.json`, syncs every file and renames the folder to its final name.
    pub fn finish(mut self) -> Result<PathBuf, SequenceError> {
        let (width, height) = self.size.unwrap_or((0, 0));
        let records = self.records.take().expect("open until finish");
        let records = records
            .into_inner()
            .map_err(|e| io_error(&self.partial)(e.into_error()))?;
        records.sync_all().map_err(io_error(&self.partial))?;
        for index in 0..self.count {
            let path = self.partial.join(format!("{index:06}.png"));
            // Opened for writing: Windows flushes only a handle that may write.
            File::options()
                .write(true)
                .open(&path)
                .and_then(|file| file.sync_all())
                .map_err(io_error(&path))?;
        }
        let meta = SequenceMeta {
            format: FORMAT.into(),
            version: VERSION,
            width,
            height,
            frames: self.count,
            source: self.source.clone(),
        };
        let meta_path = self.partial.join(META_FILE);
        let mut file = File::create(&meta_path).map_err(io_error(&meta_path))?;
        file.write_all(
            serde_json::to_string_pretty(&meta)
                .expect("plain data")
                .as_bytes(),
        )
        .and_then(|()| file.sync_all())
        .map_err(io_error(&meta_path))?;
        std::fs::rename(&self.partial, &self.destination).map_err(io_error(&self.destination))?;
        // The rename made durable: on Unix by syncing the folder; Windows has no handle to a
        // folder that can be synced (NTFS journals the rename itself).
        #[cfg(unix)]
        if let Some(parent) = self
            .destination
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
        {
            File::open(parent)
                .and_then(|dir| dir.sync_all())
                .map_err(io_error(parent))?;
        }
        Ok(self.destination.clone())
    }
}

impl Drop for SequenceWriter {
    fn drop(&mut self) {
        if self.records.is_some() {
            let _ = std::fs::remove_dir_all(&self.partial);
        }
    }
}

/// A recorded sequence on disk.
#[derive(Clone, Debug)]
pub struct Sequence {
    dir: PathBuf,
    meta: SequenceMeta,
    records: Vec<FrameRecord>,
}

impl Sequence {
    pub fn open(dir: &Path) -> Result<Self, SequenceError> {
        let meta_path = dir.join(META_FILE);
        if !meta_path.exists() {
            return Err(SequenceError::NotASequence(dir.display().to_string()));
        }
        let corrupt = |path: &Path, problem: String| SequenceError::Corrupt {
            path: path.display().to_string(),
            problem,
        };
        let text = std::fs::read_to_string(&meta_path).map_err(io_error(&meta_path))?;
        let meta: SequenceMeta =
            serde_json::from_str(&text).map_err(|e| corrupt(&meta_path, e.to_string()))?;
        if meta.format != FORMAT || meta.version != VERSION {
            return Err(corrupt(
                &meta_path,
                format!(
                    "format {} version {}, this rtrl reads {FORMAT} version {VERSION}",
                    meta.format, meta.version
                ),
            ));
        }
        let records_path = dir.join(RECORDS_FILE);
        let file = File::open(&records_path).map_err(io_error(&records_path))?;
        // As many as are listed: the count in `sequence.json` is checked against them after.
        let mut records = Vec::new();
        for (number, line) in BufReader::new(file).lines().enumerate() {
            let line = line.map_err(io_error(&records_path))?;
            let record: FrameRecord = serde_json::from_str(&line)
                .map_err(|e| corrupt(&records_path, format!("line {}: {e}", number + 1)))?;
            if record.index != number || record.file.contains(['/', '\\']) {
                return Err(corrupt(
                    &records_path,
                    format!(
                        "line {} is frame {} ({})",
                        number + 1,
                        record.index,
                        record.file
                    ),
                ));
            }
            records.push(record);
        }
        if records.len() != meta.frames {
            return Err(corrupt(
                &records_path,
                format!(
                    "{} frames listed, {META_FILE} says {}",
                    records.len(),
                    meta.frames
                ),
            ));
        }
        Ok(Self {
            dir: dir.to_owned(),
            meta,
            records,
        })
    }

    pub fn meta(&self) -> &SequenceMeta {
        &self.meta
    }

    pub fn records(&self) -> &[FrameRecord] {
        &self.records
    }

    pub fn len(&self) -> usize {
        self.records.len()
    }

    pub fn is_empty(&self) -> bool {
        self.records.is_empty()
    }

    /// Loads frame `index`, checking its size against the sequence's.
    pub fn frame(&self, index: usize) -> Result<Frame, SequenceError> {
        let record = &self.records[index];
        let file = self.dir.join(&record.file);
        let (width, height) = (self.meta.width, self.meta.height);
        let frame =
            Frame::load_png_within(&file, width, height).map_err(|e| SequenceError::Corrupt {
                path: file.display().to_string(),
                problem: format!("frame {index} is not a readable {width}×{height} frame: {e}"),
            })?;
        if (frame.width(), frame.height()) != (self.meta.width, self.meta.height) {
            return Err(SequenceError::SizeChanged {
                index,
                width: frame.width(),
                height: frame.height(),
                expected_width: self.meta.width,
                expected_height: self.meta.height,
            });
        }
        Ok(frame)
    }

    /// The frames in order, as a frame source.
    pub fn into_source(self) -> SequenceSource {
        SequenceSource {
            sequence: self,
            next: 0,
        }
    }
}

/// Plays a recorded sequence back frame by frame.
pub struct SequenceSource {
    sequence: Sequence,
    next: usize,
}

impl SequenceSource {
    /// The record of the frame returned last.
    pub fn last_record(&self) -> Option<&FrameRecord> {
        self.next.checked_sub(1).map(|k| &self.sequence.records[k])
    }
}

impl FrameSource for SequenceSource {
    type Error = SequenceError;

    fn size(&self) -> (u32, u32) {
        (self.sequence.meta.width, self.sequence.meta.height)
    }

    fn next_frame(&mut self) -> Result<Option<Frame>, SequenceError> {
        if self.next == self.sequence.len() {
            return Ok(None);
        }
        let frame = self.sequence.frame(self.next)?;
        self.next += 1;
        Ok(Some(frame))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(shade: u8) -> Frame {
        Frame::from_rgba(4, 3, vec![shade; 48], Instant::now()).unwrap()
    }

    #[test]
    fn written_sequence_reads_back_frame_for_frame() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("run");
        let mut writer = SequenceWriter::create(&path, "test").unwrap();
        for k in 0..3u8 {
            let telemetry = [f32::from(k); 11];
            writer
                .push(&frame(10 * k), Some(telemetry), Some([1.0, 0.0, -0.5]))
                .unwrap();
        }
        assert!(!path.exists(), "nothing under the final name before finish");
        writer.finish().unwrap();
        let sequence = Sequence::open(&path).unwrap();
        assert_eq!(sequence.meta().frames, 3);
        assert_eq!(sequence.records()[2].telemetry, Some([2.0; 11]));
        let mut source = sequence.into_source();
        assert_eq!(source.size(), (4, 3));
        let mut shades = vec![];
        while let Some(frame) = source.next_frame().unwrap() {
            shades.push(frame.rgba()[0]);
        }
        assert_eq!(shades, [0, 10, 20]);
        assert_eq!(source.last_record().unwrap().action, Some([1.0, 0.0, -0.5]));
    }

    #[test]
    fn unfinished_writer_leaves_nothing_and_existing_folder_is_kept() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("run");
        let mut writer = SequenceWriter::create(&path, "test").unwrap();
        writer.push(&frame(1), None, None).unwrap();
        drop(writer);
        assert!(
            std::fs::read_dir(dir.path()).unwrap().next().is_none(),
            "partial folder removed"
        );
        std::fs::create_dir(&path).unwrap();
        assert!(matches!(
            SequenceWriter::create(&path, "test"),
            Err(SequenceError::Exists(_))
        ));
        let err = Sequence::open(&path).unwrap_err().to_string();
        assert!(err.contains("is not a recorded sequence"), "{err}");
    }

    #[test]
    fn corrupt_records_are_named_with_their_line() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("run");
        let mut writer = SequenceWriter::create(&path, "test").unwrap();
        writer.push(&frame(1), None, None).unwrap();
        writer.push(&frame(2), None, None).unwrap();
        writer.finish().unwrap();
        let records = path.join(RECORDS_FILE);
        let text = std::fs::read_to_string(&records).unwrap();
        std::fs::write(&records, text.replace("\"index\":1", "\"index\":\"x\"")).unwrap();
        let err = Sequence::open(&path).unwrap_err().to_string();
        assert!(err.contains("frames.jsonl: line 2"), "{err}");
    }

    #[test]
    fn frames_of_another_size_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let mut writer = SequenceWriter::create(&dir.path().join("run"), "test").unwrap();
        writer.push(&frame(1), None, None).unwrap();
        let other = Frame::from_rgba(2, 2, vec![0; 16], Instant::now()).unwrap();
        let err = writer.push(&other, None, None).unwrap_err().to_string();
        assert_eq!(err, "frame 1 is 2×2, the sequence is 4×3");
    }
}
