//! The fast capture path on Windows, the counterpart of MIT-SHM on X11: the window found by
//! its exact title, one device-independent bitmap (a DIB section) made once and reused for
//! every frame, and one `BitBlt` of the window's client area into it per frame — what the
//! Python reference stack does for TrackMania. Sizes are the client area's, in physical pixels
//! once the process is DPI aware ([`declare_dpi_awareness`]).

use std::time::Instant;

use windows_sys::Win32::Foundation::{HWND, LPARAM, POINT, RECT};
use windows_sys::Win32::Graphics::Gdi::{
    BI_RGB, BITMAPINFO, BITMAPINFOHEADER, BitBlt, ClientToScreen, CreateCompatibleDC,
    CreateDIBSection, DIB_RGB_COLORS, DeleteDC, DeleteObject, GdiFlush, GetDC, HBITMAP, HDC,
    HGDIOBJ, ReleaseDC, SRCCOPY, SelectObject,
};
use windows_sys::Win32::UI::HiDpi::{
    DPI_AWARENESS_CONTEXT_PER_MONITOR_AWARE_V2, SetProcessDpiAwarenessContext,
};
use windows_sys::Win32::UI::WindowsAndMessaging::{
    EnumWindows, FindWindowW, GW_HWNDPREV, GWL_EXSTYLE, GetClientRect, GetWindow, GetWindowLongW,
    GetWindowRect, GetWindowTextW, IsIconic, IsWindowVisible, WS_EX_TRANSPARENT,
};

use crate::window::WindowError;

/// Makes this process per-monitor DPI aware (v2), so that window sizes and captured pixels
/// are physical pixels: on a 150 % desktop a 958×488 game window stays 958×488, not 639×325.
/// Call it first thing in `main`; a second call (or a manifest that already declared it)
/// changes nothing.
pub fn declare_dpi_awareness() {
    // SAFETY: a plain call with a documented constant; failure only means it was set before.
    unsafe { SetProcessDpiAwarenessContext(DPI_AWARENESS_CONTEXT_PER_MONITOR_AWARE_V2) };
}

fn wide(text: &str) -> Vec<u16> {
    text.encode_utf16().chain([0]).collect()
}

fn title_of(window: HWND) -> String {
    let mut buffer = [0u16; 512];
    // SAFETY: the buffer's length is passed; the call writes at most that many units.
    let len = unsafe { GetWindowTextW(window, buffer.as_mut_ptr(), buffer.len() as i32) };
    String::from_utf16_lossy(&buffer[..len.max(0) as usize])
}

fn is_shown(window: HWND) -> bool {
    // SAFETY: plain queries of a window handle; a stale handle answers false.
    unsafe { IsWindowVisible(window) != 0 && IsIconic(window) == 0 }
}

/// Titles of the visible top-level windows, topmost first, for the error that names them.
fn open_titles() -> Vec<String> {
    unsafe extern "system" fn collect(window: HWND, titles: LPARAM) -> i32 {
        // SAFETY: `titles` is the `Vec` passed to `EnumWindows` below, alive for the call.
        let titles = unsafe { &mut *(titles as *mut Vec<String>) };
        if is_shown(window) {
            let title = title_of(window);
            if !title.is_empty() && !titles.contains(&title) {
                titles.push(title);
            }
        }
        1
    }
    let mut titles: Vec<String> = Vec::new();
    // SAFETY: the callback only reads windows and pushes onto `titles`, which outlives the call.
    unsafe { EnumWindows(Some(collect), &mut titles as *mut Vec<String> as LPARAM) };
    titles
}

/// The client area of `window` on the screen.
fn client_rect(window: HWND) -> Result<RECT, WindowError> {
    let mut rect = RECT {
        left: 0,
        top: 0,
        right: 0,
        bottom: 0,
    };
    let mut origin = POINT { x: 0, y: 0 };
    // SAFETY: out-pointers to locals.
    let ok = unsafe {
        GetClientRect(window, &mut rect) != 0 && ClientToScreen(window, &mut origin) != 0
    };
    if !ok {
        return Err(WindowError::Capture(format!(
            "cannot read the window's client area: {}",
            std::io::Error::last_os_error()
        )));
    }
    Ok(RECT {
        left: origin.x,
        top: origin.y,
        right: origin.x + rect.right,
        bottom: origin.y + rect.bottom,
    })
}

fn overlaps(a: &RECT, b: &RECT) -> bool {
    a.left < b.right && b.left < a.right && a.top < b.bottom && b.top < a.bottom
}

/// The title of a visible window above `window` in the z-order that covers part of `area`.
/// Click-through windows (`WS_EX_TRANSPARENT`: the full-screen overlays of GPU drivers and
/// recorders) are not counted: they draw nothing over the game, or draw into it.
fn covered_by(window: HWND, area: &RECT) -> Option<String> {
    let mut above = window;
    loop {
        // SAFETY: walks the z-order upwards; null ends it.
        above = unsafe { GetWindow(above, GW_HWNDPREV) };
        if above.is_null() {
            return None;
        }
        // SAFETY: a plain query of a window handle.
        let click_through =
            unsafe { GetWindowLongW(above, GWL_EXSTYLE) } as u32 & WS_EX_TRANSPARENT != 0;
        if !is_shown(above) || click_through {
            continue;
        }
        let mut rect = RECT {
            left: 0,
            top: 0,
            right: 0,
            bottom: 0,
        };
        // SAFETY: out-pointer to a local.
        let known = unsafe { GetWindowRect(above, &mut rect) } != 0;
        let has_area = rect.right > rect.left && rect.bottom > rect.top;
        if known && has_area && overlaps(&rect, area) {
            return Some(title_of(above));
        }
    }
}

/// One window's client area, captured by `BitBlt` into a DIB section made once.
pub struct GdiCapture {
    window: HWND,
    window_dc: HDC,
    memory_dc: HDC,
    bitmap: HBITMAP,
    previous: HGDIOBJ,
    /// The DIB section's pixels: BGRX, top row first, `4 × width × height` bytes.
    pixels: *const u8,
    width: u32,
    height: u32,
}

// SAFETY: the handles and the DIB section belong to this value alone; GDI objects may be used
// from any thread, one at a time, which `&mut self` ensures.
unsafe impl Send for GdiCapture {}

impl GdiCapture {
    /// Finds the window titled exactly `title`, checks that it is visible, unobscured and (when
    /// given) of `expected_size`, and makes the bitmap frames are copied into.
    pub fn open(title: &str, expected_size: Option<(u32, u32)>) -> Result<Self, WindowError> {
        let name = wide(title);
        // SAFETY: a null class and a NUL-terminated title.
        let window = unsafe { FindWindowW(std::ptr::null(), name.as_ptr()) };
        if window.is_null() {
            return Err(WindowError::NotFound {
                title: title.to_owned(),
                open: open_titles(),
            });
        }
        // SAFETY: a window handle just found.
        if unsafe { IsIconic(window) } != 0 {
            return Err(WindowError::Minimized(title.to_owned()));
        }
        let area = client_rect(window)?;
        if let Some(by) = covered_by(window, &area) {
            return Err(WindowError::Obscured {
                title: title.to_owned(),
                by,
            });
        }
        let (width, height) = (
            (area.right - area.left) as u32,
            (area.bottom - area.top) as u32,
        );
        WindowError::check_size(title, (width, height), expected_size)?;
        if width == 0 || height == 0 {
            return Err(WindowError::Capture(format!(
                "the window `{title}` has an empty client area"
            )));
        }
        Self::with_bitmap(window, width, height)
    }

    fn with_bitmap(window: HWND, width: u32, height: u32) -> Result<Self, WindowError> {
        let failed = |what: &str| {
            WindowError::Capture(format!("{what}: {}", std::io::Error::last_os_error()))
        };
        // SAFETY: each handle is checked before use and released by `Drop` (or here, on error).
        unsafe {
            let window_dc = GetDC(window);
            if window_dc.is_null() {
                return Err(failed("GetDC"));
            }
            let memory_dc = CreateCompatibleDC(window_dc);
            if memory_dc.is_null() {
                ReleaseDC(window, window_dc);
                return Err(failed("CreateCompatibleDC"));
            }
            let mut info: BITMAPINFO = std::mem::zeroed();
            info.bmiHeader = BITMAPINFOHEADER {
                biSize: std::mem::size_of::<BITMAPINFOHEADER>() as u32,
                biWidth: width as i32,
                // Negative: rows top first, as frames store them.
                biHeight: -(height as i32),
                biPlanes: 1,
                biBitCount: 32,
                biCompression: BI_RGB,
                ..std::mem::zeroed()
            };
            let mut pixels = std::ptr::null_mut();
            let bitmap = CreateDIBSection(
                memory_dc,
                &info,
                DIB_RGB_COLORS,
                &mut pixels,
                std::ptr::null_mut(),
                0,
            );
            if bitmap.is_null() || pixels.is_null() {
                DeleteDC(memory_dc);
                ReleaseDC(window, window_dc);
                return Err(failed("CreateDIBSection"));
            }
            let previous = SelectObject(memory_dc, bitmap);
            Ok(Self {
                window,
                window_dc,
                memory_dc,
                bitmap,
                previous,
                pixels: pixels as *const u8,
                width,
                height,
            })
        }
    }

    pub fn size(&self) -> (u32, u32) {
        (self.width, self.height)
    }

    /// The client area's top-left corner on the screen.
    pub fn position(&self) -> Result<(i32, i32), WindowError> {
        client_rect(self.window).map(|area| (area.left, area.top))
    }

    /// Copies the client area into `rgba` (`4 × width × height` bytes, alpha 255) and returns
    /// the instant the pixels arrived. A window resized since `open` is an error, not a
    /// cropped frame.
    pub fn capture_into(&mut self, rgba: &mut [u8]) -> Result<Instant, WindowError> {
        let area = client_rect(self.window)?;
        let size = (
            (area.right - area.left) as u32,
            (area.bottom - area.top) as u32,
        );
        WindowError::check_size(&title_of(self.window), size, Some(self.size()))?;
        let (width, height) = (self.width as i32, self.height as i32);
        // SAFETY: both DCs are alive; the bitmap selected into the memory DC is this size.
        let copied = unsafe {
            BitBlt(
                self.memory_dc,
                0,
                0,
                width,
                height,
                self.window_dc,
                0,
                0,
                SRCCOPY,
            ) != 0
                && GdiFlush() != 0
        };
        let captured_at = Instant::now();
        if !copied {
            return Err(WindowError::Capture(format!(
                "BitBlt of the window failed: {}",
                std::io::Error::last_os_error()
            )));
        }
        let len = 4 * self.width as usize * self.height as usize;
        // SAFETY: the DIB section holds `len` bytes, written by GDI before `GdiFlush` returned.
        let bgrx = unsafe { std::slice::from_raw_parts(self.pixels, len) };
        for (out, pixel) in rgba[..len].chunks_exact_mut(4).zip(bgrx.chunks_exact(4)) {
            out.copy_from_slice(&[pixel[2], pixel[1], pixel[0], 255]);
        }
        Ok(captured_at)
    }
}

impl Drop for GdiCapture {
    fn drop(&mut self) {
        // SAFETY: the handles made in `with_bitmap`, released once, in reverse order.
        unsafe {
            SelectObject(self.memory_dc, self.previous);
            DeleteObject(self.bitmap);
            DeleteDC(self.memory_dc);
            ReleaseDC(self.window, self.window_dc);
        }
    }
}
