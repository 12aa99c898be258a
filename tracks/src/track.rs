//! The track model: a centreline built from straights and arcs, a road width, black border
//! walls, a start and a finish.
//!
//! # File format (`tracks/NAME.toml`)
//!
//! ```toml
//! name = "oval"
//! width = 16.0         # road width between the borders, metres
//! border = 1.5         # width of each black border wall, metres
//! closed = true        # a loop: the finish is the start line, one lap away
//! segments = [         # driven in order from the start, heading along +x
//!   { straight = 300.0 },
//!   { turn = 180.0, radius = 60.0 },   # degrees; positive turns left
//!   { straight = 300.0 },
//!   { turn = 180.0, radius = 60.0 },
//! ]
//! ```
//!
//! An open track (`closed = false`, the default, like a TrackMania map) gets 10 m of road behind
//! the start and 40 m of run-off past the finish, both capped by the border wall. A closed track
//! must end where it began, heading the same way. Every track is checked: the radius of each
//! turn at least the road's half width plus 2 m, and no two parts of the road closer than a
//! border apart.

use std::f64::consts::PI;
use std::path::Path;

use serde::{Deserialize, Serialize};

/// Spacing of the sampled centreline, metres.
pub const SAMPLE_SPACING: f64 = 0.5;
/// Road behind the start line of an open track, metres.
pub const LEAD_IN: f64 = 10.0;
/// Run-off past the finish line of an open track, metres.
pub const RUN_OFF: f64 = 40.0;

#[derive(Debug, thiserror::Error)]
pub enum TrackError {
    #[error("cannot read track file {path}: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("invalid track file {path}: {source}")]
    Parse {
        path: String,
        source: toml::de::Error,
    },
    #[error("unknown track `{name}`; built-in tracks: {known}; or generated-SEED, or a .toml file")]
    Unknown { name: String, known: String },
    #[error("track `{name}`: {problem}")]
    Invalid { name: String, problem: String },
}

/// One piece of centreline.
#[derive(Clone, Copy, Debug, PartialEq, Deserialize, Serialize)]
#[serde(untagged, deny_unknown_fields)]
pub enum Segment {
    Straight {
        straight: f64,
    },
    /// `turn` degrees (positive left) on a circle of `radius` metres.
    Turn {
        turn: f64,
        radius: f64,
    },
}

/// A track as written in its file.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct TrackSpec {
    pub name: String,
    #[serde(default = "default_width")]
    pub width: f64,
    #[serde(default = "default_border")]
    pub border: f64,
    #[serde(default)]
    pub closed: bool,
    pub segments: Vec<Segment>,
}

fn default_width() -> f64 {
    16.0
}

fn default_border() -> f64 {
    1.5
}

impl TrackSpec {
    pub fn load(path: &Path) -> Result<Self, TrackError> {
        let text = std::fs::read_to_string(path).map_err(|source| TrackError::Read {
            path: path.display().to_string(),
            source,
        })?;
        toml::from_str(&text).map_err(|source| TrackError::Parse {
            path: path.display().to_string(),
            source,
        })
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a track spec is plain TOML data")
    }
}

/// A track ready to drive and draw: the centreline sampled every [`SAMPLE_SPACING`] metres.
#[derive(Clone, Debug)]
pub struct Track {
    pub name: String,
    pub half_width: f64,
    pub border: f64,
    pub closed: bool,
    /// Centreline points.
    pub points: Vec<[f64; 2]>,
    /// Heading of the centreline at each point, radians from +x, counter-clockwise.
    pub headings: Vec<f64>,
    /// Signed curvature at each point (1/radius, positive turning left).
    pub curvature: Vec<f64>,
    /// Index of the start line.
    pub start_index: usize,
    /// Arc length from the start line to the finish line (one lap when closed).
    pub race_length: f64,
}

/// The point `length` metres along a piece that starts at `(x, y)` heading `heading` with
/// curvature `kappa`.
fn pose_along(x: f64, y: f64, heading: f64, kappa: f64, length: f64) -> [f64; 2] {
    if kappa == 0.0 {
        [x + length * heading.cos(), y + length * heading.sin()]
    } else {
        let end = heading + kappa * length;
        [
            x + (end.sin() - heading.sin()) / kappa,
            y - (end.cos() - heading.cos()) / kappa,
        ]
    }
}

/// Where a point lies relative to the centreline.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Projection {
    /// Index of the centreline segment `[index, index + 1]` closest to the point.
    pub index: usize,
    /// Arc length of the closest centreline point from the first sample.
    pub s: f64,
    /// Signed distance from the centreline, positive on the left.
    pub lateral: f64,
    /// Vector from the closest centreline point to the point.
    pub offset: [f64; 2],
}

/// A track's length at most (and a straight's, a radius's), metres: its centreline is held
/// sampled, a few MB at this length.
const MAX_LENGTH: f64 = 100_000.0;
/// A track's width at most, metres.
const MAX_WIDTH: f64 = 1_000.0;

impl Track {
    pub fn build(spec: &TrackSpec) -> Result<Self, TrackError> {
        let invalid = |problem: String| TrackError::Invalid {
            name: spec.name.clone(),
            problem,
        };
        let width = spec.width > 2.0 && spec.width <= MAX_WIDTH;
        let border = spec.border > 0.0 && spec.border <= MAX_WIDTH;
        if !width || !border {
            return Err(invalid(format!(
                "width {} and border {} must be positive (width above 2 m), each at most \
                 {MAX_WIDTH} m",
                spec.width, spec.border
            )));
        }
        let half_width = spec.width / 2.0;
        for segment in &spec.segments {
            match *segment {
                Segment::Straight { straight } if !(straight > 0.0 && straight <= MAX_LENGTH) => {
                    return Err(invalid(format!(
                        "straight of {straight} m (from 0 to {MAX_LENGTH} m)"
                    )));
                }
                Segment::Turn { turn, radius }
                    if !(half_width + 2.0..=MAX_LENGTH).contains(&radius)
                        || turn == 0.0
                        || !(-3600.0..=3600.0).contains(&turn) =>
                {
                    return Err(invalid(format!(
                        "turn of {turn}° on radius {radius} m: the radius must be at least half the width + 2 m ({} m) and at most {MAX_LENGTH} m, the turn within ±3600°",
                        half_width + 2.0
                    )));
                }
                _ => {}
            }
        }
        let mut pieces = Vec::with_capacity(spec.segments.len() + 2);
        if !spec.closed {
            pieces.push(Segment::Straight { straight: LEAD_IN });
        }
        pieces.extend_from_slice(&spec.segments);
        if !spec.closed {
            pieces.push(Segment::Straight { straight: RUN_OFF });
        }
        // Poses where each piece begins: (arc length, x, y, heading, curvature).
        let mut piece_starts = Vec::with_capacity(pieces.len());
        let (mut s0, mut x, mut y, mut heading) = (0.0, 0.0, 0.0, 0.0);
        for piece in &pieces {
            let (length, kappa) = match *piece {
                Segment::Straight { straight } => (straight, 0.0),
                Segment::Turn { turn, radius } => {
                    (turn.abs().to_radians() * radius, turn.signum() / radius)
                }
            };
            piece_starts.push((s0, x, y, heading, kappa));
            [x, y] = pose_along(x, y, heading, kappa, length);
            heading += kappa * length;
            s0 += length;
        }
        let total = s0;
        if total > MAX_LENGTH {
            return Err(invalid(format!(
                "{total:.0} m long: at most {MAX_LENGTH} m (its centreline is sampled every \
                 {SAMPLE_SPACING} m)"
            )));
        }
        let samples = (total / SAMPLE_SPACING).round() as usize + usize::from(!spec.closed);
        let piece_at = |s: f64| {
            let found = piece_starts.partition_point(|&(start, ..)| start <= s);
            piece_starts[found.saturating_sub(1)]
        };
        let (mut points, mut headings, mut curvature) = (
            Vec::with_capacity(samples),
            Vec::with_capacity(samples),
            Vec::with_capacity(samples),
        );
        for k in 0..samples {
            let s = (k as f64 * SAMPLE_SPACING).min(total);
            let (start, x, y, heading, kappa) = piece_at(s);
            points.push(pose_along(x, y, heading, kappa, s - start));
            headings.push(heading + kappa * (s - start));
            curvature.push(piece_at(s + SAMPLE_SPACING / 2.0).4);
        }
        let (start_index, race_length) = if spec.closed {
            let gap = x.hypot(y);
            let turned = heading / (2.0 * PI);
            if gap > 1.0 || (turned - turned.round()).abs() > 1e-3 || turned.round() == 0.0 {
                return Err(invalid(format!(
                    "closed, but it ends {gap:.2} m from its start after turning {:.1}°",
                    turned * 360.0
                )));
            }
            (0, total)
        } else {
            (
                (LEAD_IN / SAMPLE_SPACING).round() as usize,
                total - LEAD_IN - RUN_OFF,
            )
        };
        let track = Self {
            name: spec.name.clone(),
            half_width,
            border: spec.border,
            closed: spec.closed,
            points,
            headings,
            curvature,
            start_index,
            race_length,
        };
        track.check_no_overlap().map_err(invalid)?;
        Ok(track)
    }

    /// Arc length between two consecutive samples, metres.
    pub fn spacing(&self) -> f64 {
        SAMPLE_SPACING
    }

    /// Number of centreline segments (one per sample on a loop, one less on an open track).
    pub fn segment_count(&self) -> usize {
        if self.closed {
            self.points.len()
        } else {
            self.points.len() - 1
        }
    }

    fn next(&self, index: usize) -> usize {
        if index + 1 == self.points.len() {
            0
        } else {
            index + 1
        }
    }

    /// Arc length of the start line from the first sample.
    pub fn start_s(&self) -> f64 {
        self.start_index as f64 * SAMPLE_SPACING
    }

    /// Arc length of the whole sampled centreline.
    pub fn length(&self) -> f64 {
        self.segment_count() as f64 * SAMPLE_SPACING
    }

    /// Centreline point and heading at arc length `s` (wrapped on a loop, clamped otherwise).
    pub fn at(&self, s: f64) -> ([f64; 2], f64) {
        let s = if self.closed {
            s.rem_euclid(self.length())
        } else {
            s.clamp(0.0, self.length())
        };
        let index = ((s / SAMPLE_SPACING) as usize).min(self.segment_count() - 1);
        let t = s / SAMPLE_SPACING - index as f64;
        let [ax, ay] = self.points[index];
        let [bx, by] = self.points[self.next(index)];
        let heading_a = self.headings[index];
        let turn = self.headings[self.next(index)] - heading_a;
        let heading_b = heading_a + (turn + PI).rem_euclid(2.0 * PI) - PI;
        (
            [ax + t * (bx - ax), ay + t * (by - ay)],
            heading_a + t * (heading_b - heading_a),
        )
    }

    fn project_on(&self, point: [f64; 2], index: usize) -> (f64, f64, [f64; 2]) {
        let [ax, ay] = self.points[index];
        let [bx, by] = self.points[self.next(index)];
        let (dx, dy) = (bx - ax, by - ay);
        let t =
            (((point[0] - ax) * dx + (point[1] - ay) * dy) / (dx * dx + dy * dy)).clamp(0.0, 1.0);
        let offset = [point[0] - (ax + t * dx), point[1] - (ay + t * dy)];
        (offset[0] * offset[0] + offset[1] * offset[1], t, offset)
    }

    fn projection(&self, index: usize, t: f64, offset: [f64; 2]) -> Projection {
        let [ax, ay] = self.points[index];
        let [bx, by] = self.points[self.next(index)];
        let cross = (bx - ax) * offset[1] - (by - ay) * offset[0];
        Projection {
            index,
            s: (index as f64 + t) * SAMPLE_SPACING,
            lateral: offset[0].hypot(offset[1]).copysign(cross),
            offset,
        }
    }

    /// Closest centreline point, searching the whole track.
    pub fn project(&self, point: [f64; 2]) -> Projection {
        let (mut best, mut best_index, mut best_t, mut best_offset) =
            (f64::INFINITY, 0, 0.0, [0.0, 0.0]);
        for index in 0..self.segment_count() {
            let (d2, t, offset) = self.project_on(point, index);
            if d2 < best {
                (best, best_index, best_t, best_offset) = (d2, index, t, offset);
            }
        }
        self.projection(best_index, best_t, best_offset)
    }

    /// Closest centreline point among the segments within `window` of `hint` (what a moving car
    /// needs: O(window), not O(track)).
    pub fn project_near(&self, point: [f64; 2], hint: usize, window: usize) -> Projection {
        let count = self.segment_count();
        let (mut best, mut best_index, mut best_t, mut best_offset) =
            (f64::INFINITY, hint, 0.0, [0.0, 0.0]);
        let (low, high) = if self.closed {
            (
                hint as isize - window as isize,
                hint as isize + window as isize,
            )
        } else {
            (
                hint.saturating_sub(window) as isize,
                (hint + window).min(count - 1) as isize,
            )
        };
        for i in low..=high {
            let index = i.rem_euclid(count as isize) as usize;
            let (d2, t, offset) = self.project_on(point, index);
            if d2 < best {
                (best, best_index, best_t, best_offset) = (d2, index, t, offset);
            }
        }
        self.projection(best_index, best_t, best_offset)
    }

    /// Axis-aligned bounds of the centreline: `[min_x, min_y, max_x, max_y]`.
    pub fn bounds(&self) -> [f64; 4] {
        self.points.iter().fold(
            [
                f64::INFINITY,
                f64::INFINITY,
                f64::NEG_INFINITY,
                f64::NEG_INFINITY,
            ],
            |[x0, y0, x1, y1], &[x, y]| [x0.min(x), y0.min(y), x1.max(x), y1.max(y)],
        )
    }

    /// Parts of the road further apart along the track than three road widths must stay a
    /// road width plus both borders plus 1 m apart (their walls never touch).
    fn check_no_overlap(&self) -> Result<(), String> {
        let stride = 4; // every 2 m
        let min_gap = 2.0 * self.half_width + 2.0 * self.border + 1.0;
        let exclusion = (6.0 * self.half_width / SAMPLE_SPACING) as usize;
        let n = self.points.len();
        for i in (0..n).step_by(stride) {
            for j in (i + exclusion..n).step_by(stride) {
                let along = if self.closed {
                    (j - i).min(n - j + i)
                } else {
                    j - i
                };
                if along < exclusion {
                    continue;
                }
                let [ax, ay] = self.points[i];
                let [bx, by] = self.points[j];
                let gap = (ax - bx).hypot(ay - by);
                if gap < min_gap {
                    return Err(format!(
                        "the road comes within {gap:.1} m of itself (at {:.0} m and {:.0} m along the centreline; {min_gap:.1} m needed)",
                        i as f64 * SAMPLE_SPACING,
                        j as f64 * SAMPLE_SPACING
                    ));
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(closed: bool, segments: Vec<Segment>) -> TrackSpec {
        TrackSpec {
            name: "test".into(),
            width: 16.0,
            border: 1.5,
            closed,
            segments,
        }
    }

    #[test]
    fn arcs_are_exact() {
        let track = Track::build(&spec(
            false,
            vec![Segment::Turn {
                turn: 90.0,
                radius: 50.0,
            }],
        ))
        .unwrap();
        // After the lead-in (10 m along +x), a quarter circle to the left of radius 50.
        let (end, heading) = track.at(track.start_s() + track.race_length);
        assert!(
            (end[0] - 60.0).abs() < 1e-3 && (end[1] - 50.0).abs() < 1e-3,
            "{end:?}"
        );
        assert!((heading - PI / 2.0).abs() < 1e-3);
        assert!((track.race_length - 25.0 * PI).abs() < 1e-9);
    }

    #[test]
    fn projection_gives_signed_lateral_offset_and_arc_length() {
        let track = crate::catalogue::find("oval").unwrap();
        let p = track.project([100.0, 3.0]);
        assert!(
            (p.lateral - 3.0).abs() < 1e-9 && (p.s - 100.0).abs() < 1e-9,
            "{p:?}"
        );
        let near = track.project_near([100.0, -2.0], 190, 30);
        assert!((near.lateral + 2.0).abs() < 1e-9 && (near.s - 100.0).abs() < 1e-9);
    }

    #[test]
    fn closed_track_that_does_not_close_is_refused() {
        let err = Track::build(&spec(true, vec![Segment::Straight { straight: 100.0 }]))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("closed, but it ends 100.00 m from its start"),
            "{err}"
        );
    }

    #[test]
    fn self_crossing_and_too_tight_tracks_are_refused() {
        let loop_back = vec![
            Segment::Straight { straight: 100.0 },
            Segment::Turn {
                turn: 270.0,
                radius: 20.0,
            },
            Segment::Straight { straight: 100.0 },
        ];
        let err = Track::build(&spec(false, loop_back))
            .unwrap_err()
            .to_string();
        assert!(err.contains("comes within"), "{err}");
        let tight = vec![Segment::Turn {
            turn: 90.0,
            radius: 5.0,
        }];
        let err = Track::build(&spec(false, tight)).unwrap_err().to_string();
        assert!(err.contains("radius must be at least"), "{err}");
    }
}
