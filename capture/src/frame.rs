use std::path::Path;
use std::time::Instant;

/// Errors from building, reading or writing a [`Frame`].
#[derive(Debug, thiserror::Error)]
pub enum FrameError {
    #[error("a {width}×{height} RGBA frame needs {expected} bytes, got {actual}")]
    WrongLength {
        width: u32,
        height: u32,
        expected: usize,
        actual: usize,
    },
    #[error("cannot read image {path}: {source}")]
    Read {
        path: String,
        source: image::ImageError,
    },
    #[error("cannot write image {path}: {source}")]
    Write {
        path: String,
        source: image::ImageError,
    },
}

/// The largest side of a frame read from a file (an 8K window's).
pub const MAX_FILE_SIDE: u32 = 8192;

/// One picture of the game: tightly packed RGBA rows, top row first, and the instant it was
/// captured (what observation age is measured from).
#[derive(Clone, Debug)]
pub struct Frame {
    width: u32,
    height: u32,
    rgba: Vec<u8>,
    captured_at: Instant,
}

impl Frame {
    /// A frame from packed RGBA bytes (`4 · width · height` of them).
    pub fn from_rgba(
        width: u32,
        height: u32,
        rgba: Vec<u8>,
        captured_at: Instant,
    ) -> Result<Self, FrameError> {
        let expected = 4 * width as usize * height as usize;
        if rgba.len() != expected {
            return Err(FrameError::WrongLength {
                width,
                height,
                expected,
                actual: rgba.len(),
            });
        }
        Ok(Self {
            width,
            height,
            rgba,
            captured_at,
        })
    }

    /// Reads a PNG (or any colour type the PNG codec knows) as RGBA, stamped with now: at most
    /// [`MAX_FILE_SIDE`] pixels a side.
    pub fn load_png(path: &Path) -> Result<Self, FrameError> {
        Self::load_png_within(path, MAX_FILE_SIDE, MAX_FILE_SIDE)
    }

    /// Reads a PNG of at most `width × height` as RGBA, stamped with now. The size is checked
    /// from the header before any pixel is read, and what the decoder may allocate on the way
    /// (an inflated colour profile, other chunks) is bounded by such a frame, not by `image`'s
    /// 512 MiB default.
    pub fn load_png_within(path: &Path, width: u32, height: u32) -> Result<Self, FrameError> {
        let unreadable = |source: image::ImageError| FrameError::Read {
            path: path.display().to_string(),
            source,
        };
        let mut reader = image::ImageReader::open(path)
            .and_then(|reader| reader.with_guessed_format())
            .map_err(|e| unreadable(image::ImageError::IoError(e)))?;
        let mut limits = image::Limits::default();
        limits.max_image_width = Some(width);
        limits.max_image_height = Some(height);
        limits.max_alloc = Some(4 * u64::from(width) * u64::from(height) + (64 << 10));
        reader.limits(limits);
        let rgba = reader.decode().map_err(unreadable)?.into_rgba8();
        let (width, height) = rgba.dimensions();
        Self::from_rgba(width, height, rgba.into_raw(), Instant::now())
    }

    /// Writes the frame as an RGBA PNG.
    pub fn save_png(&self, path: &Path) -> Result<(), FrameError> {
        image::save_buffer(
            path,
            &self.rgba,
            self.width,
            self.height,
            image::ExtendedColorType::Rgba8,
        )
        .map_err(|source| FrameError::Write {
            path: path.display().to_string(),
            source,
        })
    }

    pub fn width(&self) -> u32 {
        self.width
    }

    pub fn height(&self) -> u32 {
        self.height
    }

    pub fn captured_at(&self) -> Instant {
        self.captured_at
    }

    /// The packed RGBA bytes, row by row.
    pub fn rgba(&self) -> &[u8] {
        &self.rgba
    }

    /// The `[r, g, b, a]` of the pixel at `row`, `col`, or `None` outside the frame.
    pub fn pixel(&self, row: u32, col: u32) -> Option<[u8; 4]> {
        if row >= self.height || col >= self.width {
            return None;
        }
        let at = 4 * (row as usize * self.width as usize + col as usize);
        self.rgba[at..at + 4].try_into().ok()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gradient(width: u32, height: u32) -> Frame {
        let rgba = (0..height)
            .flat_map(|row| (0..width).flat_map(move |col| [row as u8, col as u8, 7, 255]))
            .collect();
        Frame::from_rgba(width, height, rgba, Instant::now()).unwrap()
    }

    #[test]
    fn png_round_trip_keeps_every_pixel() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("frame.png");
        let frame = gradient(37, 11);
        frame.save_png(&path).unwrap();
        let back = Frame::load_png(&path).unwrap();
        assert_eq!((back.width(), back.height()), (37, 11));
        assert_eq!(back.rgba(), frame.rgba());
        assert_eq!(back.pixel(10, 36), Some([10, 36, 7, 255]));
        assert_eq!(back.pixel(11, 0), None);
    }

    #[test]
    fn wrong_byte_count_is_refused() {
        let err = Frame::from_rgba(4, 4, vec![0; 63], Instant::now()).unwrap_err();
        assert!(err.to_string().contains("needs 64 bytes, got 63"), "{err}");
    }

    #[test]
    fn unreadable_png_names_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("broken.png");
        std::fs::write(&path, b"not a png").unwrap();
        let err = Frame::load_png(&path).unwrap_err();
        assert!(err.to_string().contains("broken.png"), "{err}");
    }
}
