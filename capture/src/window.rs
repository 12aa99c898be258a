//! Live window capture: the game's window found by title and grabbed frame after frame, with
//! `xcap` on every platform and a fast path of rtrl's own on each: on Linux one X connection
//! and a shared-memory segment (MIT-SHM) reused for every frame, on Windows one GDI bitmap
//! (a DIB section) that the client area is copied into.

use std::time::Instant;

use crate::{Frame, FrameSource};

#[derive(Debug, thiserror::Error)]
pub enum WindowError {
    #[error(
        "no window titled `{title}`; open windows: {}",
        if .open.is_empty() { "none".to_owned() } else { .open.iter().map(|t| format!("`{t}`")).collect::<Vec<_>>().join(", ") }
    )]
    NotFound { title: String, open: Vec<String> },
    #[error(
        "the window `{0}` is minimized: restore it (the game must stay visible to be captured)"
    )]
    Minimized(String),
    #[error(
        "the window `{title}` is covered by `{by}`: keep the game window on top and unobscured"
    )]
    Obscured { title: String, by: String },
    #[error(
        "the window `{title}` is {width}×{height}, the pipeline expects {expected_width}×{expected_height}: resize the window (or set the capture size)"
    )]
    WrongSize {
        title: String,
        width: u32,
        height: u32,
        expected_width: u32,
        expected_height: u32,
    },
    #[error(
        "this is a Wayland session (WAYLAND_DISPLAY is set): window capture needs X11; run the game on an X11 session (or XWayland) and unset WAYLAND_DISPLAY and XDG_SESSION_TYPE"
    )]
    Wayland,
    #[error("no X display (DISPLAY is not set): start the game on an X server, or Xvfb for tests")]
    NoDisplay,
    #[error("window capture failed: {0}")]
    Capture(String),
}

impl WindowError {
    /// `Ok` when the window `title` is `size`, or when no size is expected.
    pub(crate) fn check_size(
        title: &str,
        size: (u32, u32),
        expected: Option<(u32, u32)>,
    ) -> Result<(), WindowError> {
        match expected {
            Some(expected) if size != expected => Err(WindowError::WrongSize {
                title: title.to_owned(),
                width: size.0,
                height: size.1,
                expected_width: expected.0,
                expected_height: expected.1,
            }),
            _ => Ok(()),
        }
    }
}

/// How frames are grabbed.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum CaptureMethod {
    /// The fast path: MIT-SHM on Linux (xcap where the X server lacks it), GDI on Windows.
    #[default]
    Auto,
    Xcap,
    /// MIT-SHM on one X connection (Linux only).
    Shm,
    /// A GDI bitmap of the client area (Windows only).
    Gdi,
}

impl std::str::FromStr for CaptureMethod {
    type Err = String;

    fn from_str(text: &str) -> Result<Self, String> {
        match text {
            "auto" => Ok(Self::Auto),
            "xcap" => Ok(Self::Xcap),
            "shm" => Ok(Self::Shm),
            "gdi" => Ok(Self::Gdi),
            _ => Err(format!(
                "unknown capture method `{text}`: use auto, xcap, shm (Linux) or gdi (Windows)"
            )),
        }
    }
}

enum Backend {
    Xcap(xcap::Window),
    #[cfg(target_os = "linux")]
    Shm(crate::x11_shm::ShmCapture),
    #[cfg(windows)]
    Gdi(crate::gdi::GdiCapture),
}

/// A window that frames are captured from.
pub struct WindowCapture {
    title: String,
    /// The window's top-left corner on the screen when it was opened.
    position: (i32, i32),
    width: u32,
    height: u32,
    backend: Backend,
}

fn capture_error(error: impl std::fmt::Display) -> WindowError {
    WindowError::Capture(error.to_string())
}

impl WindowCapture {
    /// Finds the window titled exactly `title`, checks it is visible, unobscured and (when
    /// `expected_size` is given) of that size, and prepares capture.
    pub fn open(
        title: &str,
        expected_size: Option<(u32, u32)>,
        method: CaptureMethod,
    ) -> Result<Self, WindowError> {
        if cfg!(target_os = "linux") {
            let wayland = std::env::var_os("WAYLAND_DISPLAY").is_some()
                || std::env::var("XDG_SESSION_TYPE").is_ok_and(|t| t == "wayland");
            if wayland {
                return Err(WindowError::Wayland);
            }
            if std::env::var_os("DISPLAY").is_none() {
                return Err(WindowError::NoDisplay);
            }
        }
        #[cfg(windows)]
        if method != CaptureMethod::Xcap {
            return Self::open_gdi(title, expected_size, method);
        }
        // Topmost first.
        let windows = xcap::Window::all().map_err(capture_error)?;
        let titles: Vec<String> = windows
            .iter()
            .map(|w| w.title().unwrap_or_default())
            .collect();
        let Some(index) = titles.iter().position(|t| t == title) else {
            let mut open: Vec<String> = titles.into_iter().filter(|t| !t.is_empty()).collect();
            open.dedup();
            return Err(WindowError::NotFound {
                title: title.to_owned(),
                open,
            });
        };
        let window = windows[index].clone();
        if window.is_minimized().map_err(capture_error)? {
            return Err(WindowError::Minimized(title.to_owned()));
        }
        let rect = |w: &xcap::Window| -> Result<(i32, i32, u32, u32), WindowError> {
            Ok((
                w.x().map_err(capture_error)?,
                w.y().map_err(capture_error)?,
                w.width().map_err(capture_error)?,
                w.height().map_err(capture_error)?,
            ))
        };
        let (x, y, width, height) = rect(&window)?;
        for (above, above_title) in windows[..index].iter().zip(&titles) {
            if above.is_minimized().unwrap_or(true) {
                continue;
            }
            let (ax, ay, aw, ah) = rect(above)?;
            let overlaps = ax < x + width as i32
                && x < ax + aw as i32
                && ay < y + height as i32
                && y < ay + ah as i32;
            if overlaps {
                return Err(WindowError::Obscured {
                    title: title.to_owned(),
                    by: above_title.clone(),
                });
            }
        }
        WindowError::check_size(title, (width, height), expected_size)?;
        let backend = Self::backend(window, width, height, method)?;
        Ok(Self {
            title: title.to_owned(),
            position: (x, y),
            width,
            height,
            backend,
        })
    }

    #[cfg(target_os = "linux")]
    fn backend(
        window: xcap::Window,
        width: u32,
        height: u32,
        method: CaptureMethod,
    ) -> Result<Backend, WindowError> {
        match method {
            CaptureMethod::Xcap => return Ok(Backend::Xcap(window)),
            CaptureMethod::Gdi => {
                return Err(WindowError::Capture(
                    "GDI capture exists only on Windows: use shm or xcap".into(),
                ));
            }
            CaptureMethod::Auto | CaptureMethod::Shm => {}
        }
        let id = window.id().map_err(capture_error)?;
        match crate::x11_shm::ShmCapture::open(id, width, height) {
            Ok(shm) => Ok(Backend::Shm(shm)),
            Err(e) if method == CaptureMethod::Auto => {
                tracing::warn!("MIT-SHM capture unavailable ({e}); using xcap");
                Ok(Backend::Xcap(window))
            }
            Err(e) => Err(capture_error(e)),
        }
    }

    #[cfg(windows)]
    fn open_gdi(
        title: &str,
        expected_size: Option<(u32, u32)>,
        method: CaptureMethod,
    ) -> Result<Self, WindowError> {
        if method == CaptureMethod::Shm {
            return Err(WindowError::Capture(
                "MIT-SHM capture exists only on Linux (X11): use gdi or xcap".into(),
            ));
        }
        let gdi = crate::gdi::GdiCapture::open(title, expected_size)?;
        let (width, height) = gdi.size();
        Ok(Self {
            title: title.to_owned(),
            position: gdi.position()?,
            width,
            height,
            backend: Backend::Gdi(gdi),
        })
    }

    #[cfg(not(target_os = "linux"))]
    fn backend(
        window: xcap::Window,
        _width: u32,
        _height: u32,
        _method: CaptureMethod,
    ) -> Result<Backend, WindowError> {
        Ok(Backend::Xcap(window))
    }

    /// Where the window's top-left corner was on the screen when it was opened.
    pub fn position(&self) -> (i32, i32) {
        self.position
    }

    pub fn title(&self) -> &str {
        &self.title
    }

    /// Which way frames are grabbed: `xcap`, `shm` or `gdi`.
    pub fn method(&self) -> &'static str {
        match self.backend {
            Backend::Xcap(_) => "xcap",
            #[cfg(target_os = "linux")]
            Backend::Shm(_) => "shm",
            #[cfg(windows)]
            Backend::Gdi(_) => "gdi",
        }
    }

    /// Grabs one frame, stamped with the instant the pixels arrived.
    pub fn capture(&mut self) -> Result<Frame, WindowError> {
        match &mut self.backend {
            Backend::Xcap(window) => {
                let image = window.capture_image().map_err(capture_error)?;
                let captured_at = Instant::now();
                let (width, height) = image.dimensions();
                WindowError::check_size(&self.title, (width, height), Some(self.size()))?;
                Frame::from_rgba(width, height, image.into_raw(), captured_at)
                    .map_err(capture_error)
            }
            #[cfg(target_os = "linux")]
            Backend::Shm(shm) => {
                let mut rgba = vec![0; 4 * self.width as usize * self.height as usize];
                let captured_at = shm.capture_into(&mut rgba).map_err(capture_error)?;
                Frame::from_rgba(self.width, self.height, rgba, captured_at).map_err(capture_error)
            }
            #[cfg(windows)]
            Backend::Gdi(gdi) => {
                let mut rgba = vec![0; 4 * self.width as usize * self.height as usize];
                let captured_at = gdi.capture_into(&mut rgba)?;
                Frame::from_rgba(self.width, self.height, rgba, captured_at).map_err(capture_error)
            }
        }
    }
}

impl FrameSource for WindowCapture {
    type Error = WindowError;

    fn size(&self) -> (u32, u32) {
        (self.width, self.height)
    }

    fn next_frame(&mut self) -> Result<Option<Frame>, WindowError> {
        self.capture().map(Some)
    }
}
