//! The pixel lidar: beams from a point near the bottom of the frame that stop at
//! the first black pixel (a track border) or the frame's edge; each beam's value is the
//! distance it reached, in pixels.

use crate::Pixels;

/// Where the beams start, where they point and what stops them. The defaults are the
/// reference system's, for a 958×488 frame; positions scale with the frame.
#[derive(Clone, Debug, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct LidarConfig {
    pub beams: usize,
    /// Angle of the first and last beam, degrees: 90 points right, 180 up, 270 left.
    pub first_angle: f64,
    pub last_angle: f64,
    /// Origin row as a share of the height (rounded down: 44·h/49) and column as a share of
    /// the width (w/2).
    pub origin_row: f64,
    pub origin_column: f64,
    /// Distance of a beam's first pixel from the origin, in pixels of a 488-pixel-high frame
    /// (scaled with the height).
    pub start_distance: f64,
    /// A pixel stops a beam when all three channels are below this.
    pub black_threshold: u8,
    /// Scans kept in the observation's history.
    pub history: usize,
}

impl Default for LidarConfig {
    fn default() -> Self {
        Self {
            beams: 19,
            first_angle: 90.0,
            last_angle: 270.0,
            origin_row: 44.0 / 49.0,
            origin_column: 0.5,
            start_distance: 20.0,
            black_threshold: 55,
            history: 4,
        }
    }
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum LidarError {
    #[error("a lidar needs at least one beam")]
    NoBeams,
    #[error("lidar origin ({row:.3}, {column:.3}) must lie inside the frame (shares in [0, 1))")]
    OriginOutside { row: f64, column: f64 },
    #[error("lidar for {expected_width}×{expected_height} frames given a {width}×{height} frame")]
    WrongSize {
        expected_width: usize,
        expected_height: usize,
        width: usize,
        height: usize,
    },
}

/// One beam: the pixels it walks, nearest first.
#[derive(Clone, Debug)]
struct Beam {
    /// `(row, column)` of each pixel.
    pixels: Vec<(u32, u32)>,
    /// Byte offset of each pixel in a packed RGBA frame.
    offsets: Vec<usize>,
}

/// A lidar for one frame size: every beam's pixels worked out once, so a scan allocates
/// nothing and only reads pixels.
#[derive(Clone, Debug)]
pub struct Lidar {
    config: LidarConfig,
    width: usize,
    height: usize,
    origin: (usize, usize),
    start: f32,
    beams: Vec<Beam>,
}

impl Lidar {
    pub fn new(config: LidarConfig, width: usize, height: usize) -> Result<Self, LidarError> {
        if config.beams == 0 {
            return Err(LidarError::NoBeams);
        }
        let inside = |share: f64| (0.0..1.0).contains(&share);
        if !inside(config.origin_row) || !inside(config.origin_column) {
            return Err(LidarError::OriginOutside {
                row: config.origin_row,
                column: config.origin_column,
            });
        }
        let origin_row = (config.origin_row * height as f64).floor();
        let origin_column = (config.origin_column * width as f64).floor();
        let start = (config.start_distance * height as f64 / 488.0).round();
        let beams = (0..config.beams)
            .map(|k| {
                let angle = if config.beams == 1 {
                    config.first_angle
                } else {
                    config.first_angle
                        + (config.last_angle - config.first_angle) * k as f64
                            / (config.beams - 1) as f64
                };
                let (sin, cos) = angle.to_radians().sin_cos();
                let mut pixels = Vec::new();
                let mut d = start;
                loop {
                    // Rounded down, as the reference system's int() of a positive number.
                    let row = (origin_row + d * cos).floor();
                    let column = (origin_column + d * sin).floor();
                    if row < 0.0 || column < 0.0 || row >= height as f64 || column >= width as f64 {
                        break;
                    }
                    pixels.push((row as u32, column as u32));
                    d += 1.0;
                }
                let offsets = pixels
                    .iter()
                    .map(|&(row, column)| 4 * (row as usize * width + column as usize))
                    .collect();
                Beam { pixels, offsets }
            })
            .collect();
        Ok(Self {
            config,
            width,
            height,
            origin: (origin_row as usize, origin_column as usize),
            start: start as f32,
            beams,
        })
    }

    pub fn config(&self) -> &LidarConfig {
        &self.config
    }

    pub fn beam_count(&self) -> usize {
        self.beams.len()
    }

    /// `(row, column)` of the origin pixel.
    pub fn origin(&self) -> (usize, usize) {
        self.origin
    }

    /// The pixel a beam reached at `distance` (its end point, for drawing).
    pub fn point(&self, beam: usize, distance: f32) -> (usize, usize) {
        let pixels = &self.beams[beam].pixels;
        let k = ((distance - self.start).max(0.0) as usize).min(pixels.len().saturating_sub(1));
        pixels.get(k).map_or(self.origin, |&(row, column)| {
            (row as usize, column as usize)
        })
    }

    fn check_size(&self, width: usize, height: usize) -> Result<(), LidarError> {
        if (width, height) == (self.width, self.height) {
            Ok(())
        } else {
            Err(LidarError::WrongSize {
                expected_width: self.width,
                expected_height: self.height,
                width,
                height,
            })
        }
    }

    /// Scans a packed RGBA frame into `out` (one distance per beam).
    pub fn scan_rgba(
        &self,
        rgba: &[u8],
        width: usize,
        height: usize,
        out: &mut [f32],
    ) -> Result<(), LidarError> {
        self.check_size(width, height)?;
        assert_eq!(rgba.len(), 4 * width * height, "packed RGBA frame");
        let threshold = self.config.black_threshold;
        for (beam, value) in self.beams.iter().zip(out.iter_mut()) {
            let stop = beam.offsets.iter().position(|&at| {
                rgba[at] < threshold && rgba[at + 1] < threshold && rgba[at + 2] < threshold
            });
            *value = self.start + stop.unwrap_or(beam.offsets.len()) as f32;
        }
        Ok(())
    }

    /// Scans any pixel source (a frame, or a renderer shading only the pixels asked for).
    pub fn scan(&self, pixels: &impl Pixels, out: &mut [f32]) -> Result<(), LidarError> {
        self.check_size(pixels.width(), pixels.height())?;
        let threshold = self.config.black_threshold;
        for (beam, value) in self.beams.iter().zip(out.iter_mut()) {
            let stop = beam.pixels.iter().position(|&(row, column)| {
                let [r, g, b] = pixels.rgb(row as usize, column as usize);
                r < threshold && g < threshold && b < threshold
            });
            *value = self.start + stop.unwrap_or(beam.pixels.len()) as f32;
        }
        Ok(())
    }

    /// The pixels each beam walks, nearest first (for ground-truth checks and pictures).
    pub fn beam_pixels(&self, beam: usize) -> impl Iterator<Item = (usize, usize)> + '_ {
        self.beams[beam]
            .pixels
            .iter()
            .map(|&(row, column)| (row as usize, column as usize))
    }

    /// The distance of the `k`-th pixel of a beam.
    pub fn distance_of(&self, k: usize) -> f32 {
        self.start + k as f32
    }
}

/// The last `depth` scans, oldest first; filled with the first scan at reset.
#[derive(Clone, Debug)]
pub struct LidarHistory {
    beams: usize,
    depth: usize,
    /// Ring buffer of `depth` scans; `newest` is the slot written last.
    scans: Vec<f32>,
    newest: usize,
}

impl LidarHistory {
    pub fn new(beams: usize, depth: usize) -> Self {
        Self {
            beams,
            depth,
            scans: vec![0.0; beams * depth],
            newest: 0,
        }
    }

    /// Every slot becomes `scan`.
    pub fn reset(&mut self, scan: &[f32]) {
        for slot in self.scans.chunks_exact_mut(self.beams) {
            slot.copy_from_slice(scan);
        }
        self.newest = 0;
    }

    /// `scan` replaces the oldest.
    pub fn push(&mut self, scan: &[f32]) {
        self.newest = (self.newest + 1) % self.depth;
        let at = self.newest * self.beams;
        self.scans[at..at + self.beams].copy_from_slice(scan);
    }

    /// Writes the scans oldest first into `out` (`depth · beams` floats).
    pub fn write_to(&self, out: &mut [f32]) {
        for (k, chunk) in out
            .chunks_exact_mut(self.beams)
            .take(self.depth)
            .enumerate()
        {
            let slot = (self.newest + 1 + k) % self.depth;
            chunk.copy_from_slice(&self.scans[slot * self.beams..(slot + 1) * self.beams]);
        }
    }

    pub fn len(&self) -> usize {
        self.beams * self.depth
    }

    pub fn is_empty(&self) -> bool {
        self.scans.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Frame;

    /// A white frame with a black vertical line at `column` and a black horizontal line at
    /// `row`.
    fn frame_with_lines(width: usize, height: usize, column: usize, row: usize) -> Frame {
        let mut rgba = vec![255u8; 4 * width * height];
        for r in 0..height {
            for c in 0..width {
                if c == column || r == row {
                    rgba[4 * (r * width + c)..4 * (r * width + c) + 3]
                        .copy_from_slice(&[10, 10, 10]);
                }
            }
        }
        Frame::from_rgba(width as u32, height as u32, rgba, std::time::Instant::now()).unwrap()
    }

    #[test]
    fn beams_follow_the_reference_geometry() {
        let lidar = Lidar::new(LidarConfig::default(), 958, 488).unwrap();
        assert_eq!(lidar.origin(), (438, 479));
        assert_eq!(lidar.beam_count(), 19);
        // Beam 0 (90°) runs right along the origin row, beam 9 (180°) straight up.
        let first: Vec<_> = lidar.beam_pixels(0).take(2).collect();
        assert_eq!(first, [(438, 499), (438, 500)]);
        let up: Vec<_> = lidar.beam_pixels(9).take(2).collect();
        assert_eq!(up, [(418, 479), (417, 479)]);
    }

    #[test]
    fn beams_stop_at_the_first_black_pixel_or_the_edge() {
        let (width, height) = (958, 488);
        let frame = frame_with_lines(width, height, 600, 100);
        let lidar = Lidar::new(LidarConfig::default(), width, height).unwrap();
        let mut scan = [0.0; 19];
        lidar
            .scan_rgba(frame.rgba(), width, height, &mut scan)
            .unwrap();
        assert_eq!(scan[0], 121.0, "right beam hits column 600 at 600 - 479 px");
        assert_eq!(scan[9], 338.0, "up beam hits row 100 at 438 - 100 px");
        assert_eq!(scan[18], 480.0, "left beam leaves the frame past column 0");
        let mut generic = [0.0; 19];
        lidar.scan(&frame, &mut generic).unwrap();
        assert_eq!(scan, generic);
    }

    #[test]
    fn wrong_frame_size_is_an_error_not_a_wrong_scan() {
        let lidar = Lidar::new(LidarConfig::default(), 958, 488).unwrap();
        let frame = frame_with_lines(256, 128, 10, 10);
        let err = lidar.scan(&frame, &mut [0.0; 19]).unwrap_err();
        assert_eq!(
            err.to_string(),
            "lidar for 958×488 frames given a 256×128 frame"
        );
    }

    #[test]
    fn history_is_oldest_first_and_reset_fills_it() {
        let mut history = LidarHistory::new(2, 4);
        history.reset(&[1.0, 1.0]);
        history.push(&[2.0, 2.0]);
        history.push(&[3.0, 3.0]);
        let mut out = [0.0; 8];
        history.write_to(&mut out);
        assert_eq!(out, [1.0, 1.0, 1.0, 1.0, 2.0, 2.0, 3.0, 3.0]);
        for k in 4..7 {
            history.push(&[k as f32; 2]);
        }
        history.write_to(&mut out);
        assert_eq!(out, [3.0, 3.0, 4.0, 4.0, 5.0, 5.0, 6.0, 6.0]);
    }
}
