//! The fast capture path on X11: one connection kept open and one System V shared-memory
//! segment the X server writes each frame into (MIT-SHM), so a frame costs one round trip and
//! one copy.

use std::time::Instant;

use xcb::{shm, x};

#[derive(Debug, thiserror::Error)]
pub enum ShmError {
    #[error("cannot connect to the X display: {0}")]
    Connect(#[from] xcb::ConnError),
    #[error("the X server has no MIT-SHM extension")]
    NoExtension,
    #[error("X request failed: {0}")]
    Request(#[from] xcb::Error),
    #[error("X request refused: {0}")]
    Protocol(#[from] xcb::ProtocolError),
    #[error("shared memory: {0}")]
    SharedMemory(std::io::Error),
    #[error("unsupported window depth {0} (24 or 32 bits expected)")]
    Depth(u8),
}

/// A shared-memory segment, detached and removed on drop.
struct Segment {
    address: *mut u8,
    len: usize,
}

impl Segment {
    fn new(len: usize) -> Result<(Self, i32), ShmError> {
        // SAFETY: plain System V calls; the result is checked before use.
        let id = unsafe { libc::shmget(libc::IPC_PRIVATE, len, libc::IPC_CREAT | 0o600) };
        if id < 0 {
            return Err(ShmError::SharedMemory(std::io::Error::last_os_error()));
        }
        // SAFETY: `id` is a segment just created; a failed attach returns (void*)-1.
        let address = unsafe { libc::shmat(id, std::ptr::null(), 0) };
        // Marked for removal now: it is freed once we and the X server detach.
        // SAFETY: `id` is ours.
        unsafe { libc::shmctl(id, libc::IPC_RMID, std::ptr::null_mut()) };
        if address as isize == -1 {
            return Err(ShmError::SharedMemory(std::io::Error::last_os_error()));
        }
        Ok((
            Self {
                address: address.cast(),
                len,
            },
            id,
        ))
    }

    fn bytes(&self) -> &[u8] {
        // SAFETY: the segment is `len` bytes, attached for our lifetime; the X server writes
        // it only during a GetImage request we wait for.
        unsafe { std::slice::from_raw_parts(self.address, self.len) }
    }
}

impl Drop for Segment {
    fn drop(&mut self) {
        // SAFETY: `address` came from shmat.
        unsafe { libc::shmdt(self.address.cast()) };
    }
}

pub struct ShmCapture {
    connection: xcb::Connection,
    window: x::Window,
    segment: Segment,
    seg: shm::Seg,
    width: u16,
    height: u16,
}

// SAFETY: the segment pointer is owned by this value alone.
unsafe impl Send for ShmCapture {}

impl ShmCapture {
    pub fn open(window_id: u32, width: u32, height: u32) -> Result<Self, ShmError> {
        let (connection, _) =
            xcb::Connection::connect_with_extensions(None, &[xcb::Extension::Shm], &[])?;
        if !connection
            .active_extensions()
            .any(|e| e == xcb::Extension::Shm)
        {
            return Err(ShmError::NoExtension);
        }
        // An X window id from the window list of this display.
        let window = xcb::XidNew::new(window_id);
        let (segment, id) = Segment::new(4 * width as usize * height as usize)?;
        let seg = connection.generate_id();
        connection.send_and_check_request(&shm::Attach {
            shmseg: seg,
            shmid: id as u32,
            read_only: false,
        })?;
        Ok(Self {
            connection,
            window,
            segment,
            seg,
            width: width as u16,
            height: height as u16,
        })
    }

    /// Grabs the window into `rgba` (packed RGBA, the window's size); returns when it was taken.
    pub fn capture_into(&mut self, rgba: &mut [u8]) -> Result<Instant, ShmError> {
        let cookie = self.connection.send_request(&shm::GetImage {
            drawable: x::Drawable::Window(self.window),
            x: 0,
            y: 0,
            width: self.width,
            height: self.height,
            plane_mask: u32::MAX,
            format: x::ImageFormat::ZPixmap as u8,
            shmseg: self.seg,
            offset: 0,
        });
        let reply = self.connection.wait_for_reply(cookie)?;
        let captured_at = Instant::now();
        if !matches!(reply.depth(), 24 | 32) {
            return Err(ShmError::Depth(reply.depth()));
        }
        // 24/32-bit ZPixmap on little-endian X servers: B, G, R, pad.
        for (out, bgrx) in rgba
            .chunks_exact_mut(4)
            .zip(self.segment.bytes().chunks_exact(4))
        {
            out.copy_from_slice(&[bgrx[2], bgrx[1], bgrx[0], 255]);
        }
        Ok(captured_at)
    }
}

impl Drop for ShmCapture {
    fn drop(&mut self) {
        let _ = self
            .connection
            .send_and_check_request(&shm::Detach { shmseg: self.seg });
    }
}
