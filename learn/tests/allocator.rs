//! `learn::allocator::keep_freed_memory`: glibc takes its settings, and a block an update's
//! size comes from the heap instead of a mapping of its own. A test binary of its own: glibc's
//! count of mapped blocks is the process's, which other tests' threads would move.

#![cfg(all(target_os = "linux", target_env = "gnu"))]

/// Blocks glibc has mapped on their own.
fn mapped_blocks() -> usize {
    // SAFETY: mallinfo2 only reads the allocator's statistics.
    unsafe { libc::mallinfo2() }.hblks
}

#[test]
fn a_megabyte_comes_from_the_heap() {
    assert!(learn::allocator::keep_freed_memory());
    let before = mapped_blocks();
    let block = std::hint::black_box(vec![1.0f32; 1 << 18]);
    assert_eq!(
        mapped_blocks(),
        before,
        "a 1 MiB block (over glibc's default 128 KiB) came from a mapping of its own"
    );
    drop(block);
}
