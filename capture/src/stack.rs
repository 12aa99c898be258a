//! The image pipeline: each frame resized to a small grey square by area
//! averaging, the last few kept as a stack, filled with the first frame at reset.

use crate::Pixels;

/// Grey value of an RGB pixel (ITU-R BT.601 luma, as OpenCV's grey conversion).
#[inline(always)]
pub fn grey([r, g, b]: [u8; 3]) -> u8 {
    ((77 * u32::from(r) + 150 * u32::from(g) + 29 * u32::from(b) + 128) >> 8) as u8
}

/// Size and depth of the image pipeline's stack.
#[derive(Clone, Debug, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct StackConfig {
    /// Side of each grey image, pixels.
    pub side: usize,
    /// Images in the stack.
    pub depth: usize,
}

/// An `[images]` setting out of range.
#[derive(Debug, thiserror::Error, PartialEq)]
#[error("[images] {0}")]
pub struct StackConfigError(pub String);

impl StackConfig {
    /// The largest side and depth a stack may have: a 1024×1024×16 stack is 16 MiB a step.
    pub const MAX_SIDE: usize = 1024;
    pub const MAX_DEPTH: usize = 16;

    pub fn validate(&self) -> Result<(), StackConfigError> {
        if !(8..=Self::MAX_SIDE).contains(&self.side)
            || !(1..=Self::MAX_DEPTH).contains(&self.depth)
        {
            return Err(StackConfigError(format!(
                "side = {} must lie in 8 … {} and depth = {} in 1 … {}",
                self.side,
                Self::MAX_SIDE,
                self.depth,
                Self::MAX_DEPTH
            )));
        }
        Ok(())
    }
}

impl Default for StackConfig {
    fn default() -> Self {
        Self { side: 64, depth: 4 }
    }
}

/// Area-averaging resize from one frame size to a `side`×`side` grey image, with the source
/// rows and columns of every output pixel worked out once.
#[derive(Clone, Debug)]
pub struct GreyResizer {
    width: usize,
    height: usize,
    side: usize,
    /// Source row range and column range of each output row / column.
    rows: Vec<(usize, usize)>,
    columns: Vec<(usize, usize)>,
}

impl GreyResizer {
    pub fn new(width: usize, height: usize, side: usize) -> Self {
        let spans = |source: usize| {
            (0..side)
                .map(|k| {
                    let start = k * source / side;
                    let end = ((k + 1) * source / side).max(start + 1).min(source);
                    (start, end)
                })
                .collect()
        };
        Self {
            width,
            height,
            side,
            rows: spans(height),
            columns: spans(width),
        }
    }

    pub fn side(&self) -> usize {
        self.side
    }

    /// Resizes `pixels` into `out` (`side · side` bytes, row-major).
    pub fn resize(&self, pixels: &impl Pixels, out: &mut [u8]) {
        assert_eq!(
            (pixels.width(), pixels.height()),
            (self.width, self.height),
            "frame size"
        );
        assert_eq!(out.len(), self.side * self.side, "output size");
        for (&(r0, r1), out_row) in self.rows.iter().zip(out.chunks_exact_mut(self.side)) {
            for (&(c0, c1), value) in self.columns.iter().zip(out_row.iter_mut()) {
                let mut sum = 0u32;
                for row in r0..r1 {
                    for column in c0..c1 {
                        sum += u32::from(grey(pixels.rgb(row, column)));
                    }
                }
                let count = ((r1 - r0) * (c1 - c0)) as u32;
                *value = ((sum + count / 2) / count) as u8;
            }
        }
    }
}

/// The last `depth` grey images, oldest first.
#[derive(Clone, Debug)]
pub struct FrameStack {
    resizer: GreyResizer,
    depth: usize,
    images: Vec<u8>,
    newest: usize,
}

impl FrameStack {
    pub fn from_config(width: usize, height: usize, config: &StackConfig) -> Self {
        Self::new(width, height, config.side, config.depth)
    }

    /// A stack of `depth` images of `side`×`side` from `width`×`height` frames.
    pub fn new(width: usize, height: usize, side: usize, depth: usize) -> Self {
        Self {
            resizer: GreyResizer::new(width, height, side),
            depth,
            images: vec![0; side * side * depth],
            newest: 0,
        }
    }

    fn image_len(&self) -> usize {
        self.resizer.side * self.resizer.side
    }

    /// Every slot becomes the first frame of the episode.
    pub fn reset(&mut self, pixels: &impl Pixels) {
        let len = self.image_len();
        self.resizer.resize(pixels, &mut self.images[..len]);
        let (first, rest) = self.images.split_at_mut(len);
        for slot in rest.chunks_exact_mut(len) {
            slot.copy_from_slice(first);
        }
        self.newest = 0;
    }

    /// The frame replaces the oldest image.
    pub fn push(&mut self, pixels: &impl Pixels) {
        let len = self.image_len();
        self.newest = (self.newest + 1) % self.depth;
        let at = self.newest * len;
        self.resizer.resize(pixels, &mut self.images[at..at + len]);
    }

    /// The images oldest first, each `side · side` bytes.
    pub fn images(&self) -> impl Iterator<Item = &[u8]> {
        let len = self.image_len();
        (0..self.depth).map(move |k| {
            let slot = (self.newest + 1 + k) % self.depth;
            &self.images[slot * len..(slot + 1) * len]
        })
    }

    /// Writes the stack oldest first into `out` as floats scaled by 1/256.
    pub fn write_to(&self, out: &mut [f32]) {
        for (value, &pixel) in out.iter_mut().zip(self.images().flatten()) {
            *value = f32::from(pixel) / 256.0;
        }
    }

    pub fn side(&self) -> usize {
        self.resizer.side
    }

    pub fn depth(&self) -> usize {
        self.depth
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Frame;

    fn flat(width: usize, height: usize, rgb: impl Fn(usize, usize) -> [u8; 3]) -> Frame {
        let mut rgba = Vec::with_capacity(4 * width * height);
        for row in 0..height {
            for column in 0..width {
                let [r, g, b] = rgb(row, column);
                rgba.extend_from_slice(&[r, g, b, 255]);
            }
        }
        Frame::from_rgba(width as u32, height as u32, rgba, std::time::Instant::now()).unwrap()
    }

    #[test]
    fn area_average_of_a_checkerboard_is_its_mean() {
        // 256×128 → 64×64: each output pixel averages a 4×2 block of alternating 0 and 200.
        let frame = flat(
            256,
            128,
            |r, c| if (r + c) % 2 == 0 { [0; 3] } else { [200; 3] },
        );
        let resizer = GreyResizer::new(256, 128, 64);
        let mut out = vec![0; 64 * 64];
        resizer.resize(&frame, &mut out);
        assert!(out.iter().all(|&v| v == 100), "{:?}", &out[..8]);
    }

    #[test]
    fn grey_weights_follow_bt601() {
        assert_eq!(grey([255, 255, 255]), 255);
        assert_eq!(grey([255, 0, 0]), 77);
        assert_eq!(grey([0, 255, 0]), 149);
        assert_eq!(grey([0, 0, 255]), 29);
    }

    #[test]
    fn stack_resets_to_the_first_frame_and_keeps_oldest_first() {
        let shade = |v: u8| flat(8, 8, move |_, _| [v; 3]);
        let mut stack = FrameStack::new(8, 8, 4, 4);
        stack.reset(&shade(10));
        stack.push(&shade(20));
        let firsts: Vec<u8> = stack.images().map(|image| image[0]).collect();
        assert_eq!(firsts, [10, 10, 10, 20]);
        for v in [30, 40, 50] {
            stack.push(&shade(v));
        }
        let firsts: Vec<u8> = stack.images().map(|image| image[0]).collect();
        assert_eq!(firsts, [20, 30, 40, 50]);
        let mut floats = vec![0.0; 4 * 16];
        stack.write_to(&mut floats);
        assert_eq!(floats[0], 20.0 / 256.0);
        assert_eq!(floats[63], 50.0 / 256.0);
    }
}
