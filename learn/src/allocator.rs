//! The C allocator's settings for learning. An update frees and allocates the same few
//! megabytes of activations, gradients and libtorch temporaries every time; glibc's malloc by
//! default serves blocks over 128 KiB from fresh `mmap`s and gives freed memory at the heap's
//! top back to the OS, so each update page-faults its buffers in again — measured at about 480
//! faults an update, and up to a third of a SAC update's time (docs/learning.md, *Update
//! speed*). Keeping freed memory for reuse removes that.

/// Keeps the memory an update frees for the next one: blocks up to 32 MiB (an update's largest
/// buffer is a few hundred KiB; the replay memory's arrays, far larger, still get their own
/// mappings) come from the heap, and up to 256 MiB of free heap stay mapped. Process-wide and
/// idempotent; call it once before learning. Whether glibc took the settings (elsewhere than
/// glibc there is nothing to set: false).
pub fn keep_freed_memory() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        const MMAP_THRESHOLD: libc::c_int = 32 << 20;
        const TRIM_THRESHOLD: libc::c_int = 256 << 20;
        // SAFETY: mallopt only sets the allocator's parameters; it returns 0 where it refuses
        // one, which leaves glibc's default in place.
        let set = unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD) == 1
                && libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD) == 1
        };
        if !set {
            tracing::warn!("glibc refused the allocator settings: updates may page-fault");
        }
        set
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    false
}
