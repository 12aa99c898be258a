//! Reference paths: the positions of one lap driven to the finish, resampled at a fixed
//! spacing. The progress reward measures how far along such a path the car has come.
//!
//! # File format (`NAME.path.json`, version 1)
//!
//! ```json
//! {"format": "rtrl-path", "version": 1, "spacing": 0.1, "source": "telemetry 127.0.0.1:9000",
//!  "length": 1668.2, "points": [[x, y, z], ...]}
//! ```
//!
//! Positions are the telemetry's (metres, `y` up), one every `spacing` metres along the
//! driven line, first to last. Files are written atomically (a temporary file in the same
//! folder, synced, then renamed over the target).

use std::io::Write;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::Telemetry;

pub const FORMAT: &str = "rtrl-path";
pub const VERSION: u32 = 1;
/// The most points a resampled path may have (100 km at 0.1 m): more is a position gone wild,
/// refused before it allocates.
pub const MAX_POINTS: usize = 1_000_000;

#[derive(Debug, thiserror::Error)]
pub enum PathError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("{path} is not a valid reference path: {problem}")]
    Invalid { path: String, problem: String },
    #[error("a reference path needs at least two distinct positions (the car never moved?)")]
    TooShort,
}

/// A resampled demonstration lap.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReferencePath {
    pub format: String,
    pub version: u32,
    /// Metres between consecutive points.
    pub spacing: f64,
    /// Where it was recorded from.
    pub source: String,
    /// Length of the driven line, metres.
    pub length: f64,
    pub points: Vec<[f64; 3]>,
}

impl ReferencePath {
    /// Resamples `positions` (in driving order) every `spacing` metres along the line through
    /// them, by linear interpolation; repeated positions are skipped.
    pub fn resample(positions: &[[f64; 3]], spacing: f64, source: &str) -> Result<Self, PathError> {
        assert!(spacing > 0.0, "spacing must be positive");
        let invalid = |problem: String| PathError::Invalid {
            path: source.to_owned(),
            problem,
        };
        if let Some(far) = positions.iter().find(|p| {
            p.iter()
                .any(|v| !v.is_finite() || v.abs() > f64::from(Telemetry::MAX_POSITION))
        }) {
            return Err(invalid(format!(
                "the position {far:?} is not a finite number within ±{} m",
                Telemetry::MAX_POSITION
            )));
        }
        let line: f64 = positions.windows(2).map(|p| distance(p[0], p[1])).sum();
        if line / spacing > MAX_POINTS as f64 {
            return Err(invalid(format!(
                "{line:.0} m at {spacing} m spacing would be more than {MAX_POINTS} points"
            )));
        }
        let mut points = Vec::new();
        // Length of the line before the current pair, and the index of the next point due.
        let mut length = 0.0;
        let mut next = 0usize;
        for pair in positions.windows(2) {
            let (a, b) = (pair[0], pair[1]);
            let step = distance(a, b);
            if step == 0.0 {
                continue;
            }
            // Point k lies k·spacing along the line (a tolerance keeps the exact end point).
            while next as f64 * spacing <= length + step + 1e-9 {
                let t = ((next as f64 * spacing - length) / step).min(1.0);
                points.push(std::array::from_fn(|i| a[i] + t * (b[i] - a[i])));
                next += 1;
            }
            length += step;
        }
        if points.len() < 2 {
            return Err(PathError::TooShort);
        }
        Ok(Self {
            format: FORMAT.into(),
            version: VERSION,
            spacing,
            source: source.to_owned(),
            length,
            points,
        })
    }

    pub fn load(path: &Path) -> Result<Self, PathError> {
        let text = std::fs::read_to_string(path).map_err(|source| PathError::Io {
            path: path.display().to_string(),
            source,
        })?;
        let invalid = |problem: String| PathError::Invalid {
            path: path.display().to_string(),
            problem,
        };
        let demo: Self = serde_json::from_str(&text).map_err(|e| invalid(e.to_string()))?;
        if demo.format != FORMAT || demo.version != VERSION {
            return Err(invalid(format!(
                "format {} version {}, this rtrl reads {FORMAT} version {VERSION}",
                demo.format, demo.version
            )));
        }
        if demo.points.len() < 2 || demo.spacing.is_nan() || demo.spacing <= 0.0 {
            return Err(invalid(format!(
                "{} points at spacing {}",
                demo.points.len(),
                demo.spacing
            )));
        }
        if demo.points.iter().flatten().any(|v| !v.is_finite()) {
            return Err(invalid("a position is not a finite number".into()));
        }
        Ok(demo)
    }

    /// Writes the path atomically: a hidden temporary file beside it, synced, renamed over
    /// `path` (and on Unix the folder synced), on Windows too.
    pub fn save(&self, path: &Path) -> Result<(), PathError> {
        let io = |source| PathError::Io {
            path: path.display().to_string(),
            source,
        };
        let mut rounded = self.clone();
        for point in &mut rounded.points {
            *point = point.map(|v| (v * 1000.0).round() / 1000.0);
        }
        let text = serde_json::to_string(&rounded).expect("a path is plain data");
        let mut file = atomic_write_file::AtomicWriteFile::open(path).map_err(io)?;
        file.write_all(text.as_bytes()).map_err(io)?;
        file.commit().map_err(io)
    }
}

pub(crate) fn distance(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resampling_puts_points_every_spacing_along_the_line() {
        // An L: 1 m along x, then 0.5 m along z, with a repeated point.
        let corner = [
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [1.0, 0.0, 0.5],
        ];
        let path = ReferencePath::resample(&corner, 0.25, "test").unwrap();
        assert_eq!(path.length, 1.5);
        let expected = [
            [0.0, 0.0, 0.0],
            [0.25, 0.0, 0.0],
            [0.5, 0.0, 0.0],
            [0.75, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [1.0, 0.0, 0.25],
            [1.0, 0.0, 0.5],
        ];
        assert_eq!(path.points.len(), expected.len());
        for (got, want) in path.points.iter().zip(expected) {
            assert!(distance(*got, want) < 1e-12, "{got:?} vs {want:?}");
        }
    }

    #[test]
    fn a_position_no_car_reaches_is_refused_before_anything_is_allocated() {
        for wild in [f64::INFINITY, f64::NAN, 1e30] {
            let line = [[0.0, 0.0, 0.0], [wild, 0.0, 0.0], [2.0, 0.0, 0.0]];
            let err = ReferencePath::resample(&line, 0.1, "feed").unwrap_err();
            assert!(
                err.to_string().contains("is not a finite number within"),
                "{err}"
            );
        }
        // Within the map's bounds, but more points than any lap.
        let long = [[0.0, 0.0, 0.0], [90_000.0, 0.0, 0.0]];
        let err = ReferencePath::resample(&long, 0.01, "feed").unwrap_err();
        assert!(
            err.to_string().contains("more than 1000000 points"),
            "{err}"
        );
    }

    #[test]
    fn a_car_that_never_moved_gives_no_path() {
        let still = [[3.0, 0.0, 4.0]; 10];
        assert!(matches!(
            ReferencePath::resample(&still, 0.1, "test"),
            Err(PathError::TooShort)
        ));
    }

    #[test]
    fn saved_path_loads_back_and_corrupt_files_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("lap.path.json");
        let line = [[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]];
        let path = ReferencePath::resample(&line, 0.1, "test").unwrap();
        path.save(&file).unwrap();
        let back = ReferencePath::load(&file).unwrap();
        assert_eq!(back.points.len(), 101);
        assert_eq!(back.points[37], [3.7, 0.0, 0.0]);
        assert_eq!(
            std::fs::read_dir(dir.path()).unwrap().count(),
            1,
            "no temporary left"
        );
        std::fs::write(&file, r#"{"format":"rtrl-path","version":1}"#).unwrap();
        let err = ReferencePath::load(&file).unwrap_err().to_string();
        assert!(
            err.contains("lap.path.json is not a valid reference path"),
            "{err}"
        );
    }
}
