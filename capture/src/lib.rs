//! Frames: everything that turns the game's picture into what the policy sees.
//!
//! The [`Frame`] type (RGBA pixels and the instant they were captured), sources of frames
//! (window capture, recorded sequences), the pixel lidar and the grey frame stack
//!. It links no libtorch and type-checks for Windows.

pub mod agent_view;
mod frame;
#[cfg(windows)]
pub mod gdi;
pub mod lidar;
pub mod sequence;
pub mod stack;
pub mod window;
#[cfg(target_os = "linux")]
mod x11_shm;

pub use frame::{Frame, FrameError};
pub use lidar::{Lidar, LidarConfig, LidarHistory};
pub use sequence::{Sequence, SequenceWriter};
pub use stack::{FrameStack, GreyResizer, StackConfig, StackConfigError};
pub use window::{CaptureMethod, WindowCapture, WindowError};

/// Where frames come from: a live window, a recorded sequence.
pub trait FrameSource {
    type Error: std::error::Error + Send + Sync + 'static;

    /// Width and height of every frame it gives.
    fn size(&self) -> (u32, u32);

    /// The next frame, or `None` once the source has no more (a sequence's end).
    fn next_frame(&mut self) -> Result<Option<Frame>, Self::Error>;
}

/// Anything that answers "what colour is this pixel": a captured frame, or a renderer that
/// shades only the pixels it is asked for.
pub trait Pixels {
    fn width(&self) -> usize;
    fn height(&self) -> usize;
    /// Red, green and blue of the pixel at `row`, `column` (inside the frame).
    fn rgb(&self, row: usize, column: usize) -> [u8; 3];
}

/// Red, green and blue of a pixel of a packed RGBA buffer `width` pixels wide.
#[inline]
fn rgb_at(rgba: &[u8], width: usize, row: usize, column: usize) -> [u8; 3] {
    let at = 4 * (row * width + column);
    [rgba[at], rgba[at + 1], rgba[at + 2]]
}

/// A packed RGBA buffer borrowed as [`Pixels`] (a frame drawn in place, no copy).
#[derive(Clone, Copy, Debug)]
pub struct RgbaPixels<'a> {
    rgba: &'a [u8],
    width: usize,
    height: usize,
}

impl<'a> RgbaPixels<'a> {
    /// `rgba` must hold `4 · width · height` bytes.
    pub fn new(rgba: &'a [u8], width: usize, height: usize) -> Self {
        assert_eq!(rgba.len(), 4 * width * height, "RGBA buffer size");
        Self {
            rgba,
            width,
            height,
        }
    }
}

impl Pixels for RgbaPixels<'_> {
    fn width(&self) -> usize {
        self.width
    }

    fn height(&self) -> usize {
        self.height
    }

    #[inline]
    fn rgb(&self, row: usize, column: usize) -> [u8; 3] {
        rgb_at(self.rgba, self.width, row, column)
    }
}

impl Pixels for Frame {
    fn width(&self) -> usize {
        Frame::width(self) as usize
    }

    fn height(&self) -> usize {
        Frame::height(self) as usize
    }

    #[inline]
    fn rgb(&self, row: usize, column: usize) -> [u8; 3] {
        rgb_at(self.rgba(), Frame::width(self) as usize, row, column)
    }
}
