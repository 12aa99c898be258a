//! A sample batch's lengths checked on the wire, before anything is allocated for them.
//!
//! Protobuf lets a few bytes stand for a large decoded value: an empty `Step` is 2 bytes on the
//! wire and a `proto::Step` of over a hundred in memory, so 64 MiB of empty steps would decode
//! into gigabytes (and a `Vec` growing by doubling holds up to twice that while it grows). This
//! walk reads the batch's tags and lengths only, adds up an upper bound of what decoding it
//! would allocate, and counts its observations; a batch over either bound is refused unread.

use std::mem::size_of;

use prost::Message;
use prost::bytes::Buf;
use prost::encoding::{WireType, decode_key, decode_varint};

use super::proto;
use super::samples::MAX_BATCH_STEPS;

/// What decoding may allocate: this many times the message's bytes, plus
/// [`STRUCT_ALLOWANCE`]. A lidar step is ~370 bytes on the wire and ~600 in memory, counted
/// with a growing `Vec`'s slack.
pub const MAX_DECODED_RATIO: usize = 4;
/// The structs of the [`MAX_BATCH_STEPS`] observations a batch may hold: a small env's step
/// (the pendulum's: 3 floats) is a few dozen bytes on the wire and a `proto::Step` of over a
/// hundred in memory, so small messages may decode into more than 4× their bytes — never into
/// more than this besides. For a message of the default `max_message_bytes` (64 MiB) the whole
/// bound is under 4.5× its bytes.
pub const STRUCT_ALLOWANCE: usize = 32 << 20;

/// The batch in `payload`, decoded only if what it would allocate is within bounds.
pub fn decode_batch(payload: &[u8]) -> Result<proto::SampleBatch, String> {
    let mut tally = Tally::default();
    walk(payload, Kind::SampleBatch, &mut tally)?;
    let bound = MAX_DECODED_RATIO * payload.len() + STRUCT_ALLOWANCE;
    if tally.observations > MAX_BATCH_STEPS {
        return Err(format!(
            "{} observations (at most {MAX_BATCH_STEPS} a batch)",
            tally.observations
        ));
    }
    if tally.bytes > bound {
        return Err(format!(
            "its {} bytes would decode into about {} (at most {MAX_DECODED_RATIO}× a batch's \
             bytes and {STRUCT_ALLOWANCE} more): refused unread",
            payload.len(),
            tally.bytes
        ));
    }
    proto::SampleBatch::decode(payload).map_err(|e| e.to_string())
}

#[derive(Default)]
struct Tally {
    /// An upper bound of the bytes decoding allocates.
    bytes: usize,
    /// Segments' first observations and steps.
    observations: usize,
}

impl Tally {
    fn add(&mut self, bytes: usize) {
        self.bytes = self.bytes.saturating_add(bytes);
    }
}

/// The message types of a sample batch.
#[derive(Clone, Copy)]
enum Kind {
    SampleBatch,
    Segment,
    Step,
    Observation,
    EpisodeSummary,
    Weights,
    Tensor,
    PolicyShape,
    /// Scalars only (Delays, LoopFigures).
    Flat,
}

/// What a length-delimited field of a message holds.
enum Field {
    /// One message (an `Option` in its parent, allocated inline: nothing on the heap).
    Message(Kind),
    /// One of a repeated message: its struct on the heap, twice over for a growing `Vec`.
    Element(Kind, usize),
    /// Bytes or a string: their length.
    Bytes,
    /// Packed repeated scalars of this many bytes each, from their wire encoding.
    Packed { fixed: Option<usize>, each: usize },
    /// Not a length-delimited field of ours: skipped by the decoder.
    Unknown,
}

fn field(kind: Kind, number: u32) -> Field {
    use Field::*;
    match (kind, number) {
        (Kind::SampleBatch, 1) => Bytes,
        (Kind::SampleBatch, 3) => Element(Kind::Segment, size_of::<proto::Segment>()),
        (Kind::SampleBatch, 4) => Element(Kind::EpisodeSummary, size_of::<proto::EpisodeSummary>()),
        (Kind::Segment, 1) => Message(Kind::Observation),
        (Kind::Segment, 2) => Element(Kind::Step, size_of::<proto::Step>()),
        (Kind::Step, 1) => Packed {
            fixed: Some(4),
            each: 4,
        },
        (Kind::Step, 5) => Message(Kind::Flat),
        (Kind::Step, 6) => Message(Kind::Observation),
        (Kind::Observation, 1) => Packed {
            fixed: Some(4),
            each: 4,
        },
        (Kind::Observation, 2) => Element(Kind::Flat, size_of::<Vec<u8>>()),
        (Kind::EpisodeSummary, 7) => Message(Kind::Flat),
        (Kind::EpisodeSummary, 9) => Message(Kind::Weights),
        (Kind::Weights, 3) => Message(Kind::PolicyShape),
        (Kind::Weights, 4) => Element(Kind::Tensor, size_of::<proto::Tensor>()),
        (Kind::Tensor, 1 | 3) => Bytes,
        (Kind::Tensor, 2) | (Kind::PolicyShape, 5..=7) => Packed {
            fixed: None,
            each: 8,
        },
        _ => Unknown,
    }
}

/// A repeated scalar sent unpacked (one tag each): its element's size in memory.
fn unpacked(kind: Kind, number: u32, wire: WireType) -> Option<usize> {
    match (kind, number, wire) {
        (Kind::Step | Kind::Observation, 1, WireType::ThirtyTwoBit) => Some(4),
        (Kind::Tensor, 2, WireType::Varint) | (Kind::PolicyShape, 5..=7, WireType::Varint) => {
            Some(8)
        }
        _ => None,
    }
}

/// Adds up what `bytes`, a message of `kind`, decodes into (its own struct is the parent's).
fn walk(mut bytes: &[u8], kind: Kind, tally: &mut Tally) -> Result<(), String> {
    let malformed = |e: prost::DecodeError| format!("malformed: {e}");
    if matches!(kind, Kind::Segment | Kind::Step) {
        tally.observations += 1;
    }
    while bytes.has_remaining() {
        let (number, wire) = decode_key(&mut bytes).map_err(malformed)?;
        match wire {
            WireType::LengthDelimited => {
                let len = decode_varint(&mut bytes).map_err(malformed)?;
                let len = usize::try_from(len)
                    .ok()
                    .filter(|&len| len <= bytes.len())
                    .ok_or("malformed: a length past the message's end")?;
                let (value, rest) = bytes.split_at(len);
                bytes = rest;
                match field(kind, number) {
                    Field::Message(inner) => walk(value, inner, tally)?,
                    Field::Element(inner, size) => {
                        tally.add(2 * size);
                        match inner {
                            // A frame's bytes.
                            Kind::Flat => tally.add(len),
                            inner => walk(value, inner, tally)?,
                        }
                    }
                    Field::Bytes => tally.add(len),
                    Field::Packed { fixed, each } => {
                        let count = match fixed {
                            Some(width) => len / width,
                            None => value.iter().filter(|&&b| b < 0x80).count(),
                        };
                        tally.add(2 * count * each);
                    }
                    Field::Unknown => {}
                }
            }
            WireType::Varint => {
                decode_varint(&mut bytes).map_err(malformed)?;
                if let Some(size) = unpacked(kind, number, wire) {
                    tally.add(2 * size);
                }
            }
            WireType::ThirtyTwoBit | WireType::SixtyFourBit => {
                let width = if wire == WireType::ThirtyTwoBit { 4 } else { 8 };
                if bytes.len() < width {
                    return Err("malformed: a value past the message's end".into());
                }
                bytes.advance(width);
                if let Some(size) = unpacked(kind, number, wire) {
                    tally.add(2 * size);
                }
            }
            WireType::StartGroup | WireType::EndGroup => {
                return Err("malformed: groups are not part of rtrl's protocol".into());
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn step() -> proto::Step {
        proto::Step {
            action: vec![0.1, -0.2, 0.3],
            reward: 0.5,
            delays: Some(proto::Delays {
                omega: 1,
                alpha: 1,
                kappa: 0,
            }),
            next: Some(proto::Observation {
                floats: vec![0.25; 83],
                frames: vec![],
            }),
            ..Default::default()
        }
    }

    #[test]
    fn an_honest_batch_decodes_as_prost_decodes_it() {
        let batch = proto::SampleBatch {
            worker: "w".into(),
            sequence: 3,
            segments: vec![proto::Segment {
                first: step().next,
                steps: vec![step(); 100],
            }],
            ..Default::default()
        };
        let payload = batch.encode_to_vec();
        assert_eq!(decode_batch(&payload).unwrap(), batch);
    }

    #[test]
    fn the_struct_allowance_holds_a_full_batch_of_small_steps() {
        // Twice a step's struct: a `Vec` of them growing by doubling.
        assert!(2 * MAX_BATCH_STEPS * size_of::<proto::Step>() <= STRUCT_ALLOWANCE);
    }

    #[test]
    fn empty_steps_in_bulk_are_refused_unread() {
        let batch = proto::SampleBatch {
            episodes: vec![proto::EpisodeSummary::default(); 1_000_000],
            ..Default::default()
        };
        let error = decode_batch(&batch.encode_to_vec()).unwrap_err();
        assert!(error.contains("refused unread"), "{error}");
        let many = proto::SampleBatch {
            segments: vec![proto::Segment::default(); MAX_BATCH_STEPS + 1],
            ..Default::default()
        };
        let error = decode_batch(&many.encode_to_vec()).unwrap_err();
        assert!(error.contains("observations"), "{error}");
    }

    #[test]
    fn a_length_past_the_end_or_a_group_is_malformed() {
        // Field 3 (segments), length 100, with 2 bytes after it.
        assert!(
            decode_batch(&[0x1a, 100, 0, 0])
                .unwrap_err()
                .contains("past")
        );
        // Field 3 as a start-group.
        assert!(decode_batch(&[0x1b]).unwrap_err().contains("groups"));
    }
}
