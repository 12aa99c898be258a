//! Hostile input for the tests of decoders that take network or file input
//! (`remote/tests/fuzz_wire.rs`, `remote/tests/png_bomb.rs`, `policy/tests/fuzz_policy_file.rs`,
//! `learn/tests/fuzz_checkpoint.rs`): a counting allocator ([`peak_allocation`]) and a seeded
//! mutation fuzzer ([`fuzz`]): valid bytes flipped, cut, repeated and spliced, each case
//! decoded under the counter. Bounded in time (3 s a
//! decoder unless `RTRL_FUZZ_SECONDS` says otherwise) so it runs in every test run.
//! A test binary that includes it counts the allocations of each thread that measures.

// Each test binary that includes it uses part of it.
#![allow(dead_code)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::time::{Duration, Instant};

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Counts the bytes the measuring thread allocates and frees: the other tests of the binary run
/// in threads beside it (one builds a 64 MiB colour profile), and their allocations are not the
/// decoder's.
struct Counting;

thread_local! {
    /// Whether this thread is measuring, its bytes in use since it started, and their peak.
    static MEASURING: Cell<bool> = const { Cell::new(false) };
    static IN_USE: Cell<isize> = const { Cell::new(0) };
    static PEAK: Cell<isize> = const { Cell::new(0) };
}

/// Adds `bytes` (negative: freed) to the measuring thread's count.
fn count(bytes: isize) {
    if MEASURING.try_with(Cell::get).unwrap_or(false) {
        let now = IN_USE.with(|in_use| {
            in_use.set(in_use.get() + bytes);
            in_use.get()
        });
        PEAK.with(|peak| peak.set(peak.get().max(now)));
    }
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count(layout.size() as isize);
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        count(-(layout.size() as isize));
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static COUNTING: Counting = Counting;

fn seconds() -> Duration {
    let seconds = std::env::var("RTRL_FUZZ_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(3.0);
    Duration::from_secs_f64(seconds)
}

/// `bytes` changed in one to four ways: bytes overwritten, a cut, a range repeated, a run of
/// 0xff (huge varints), a splice of another place.
fn mutate(bytes: &[u8], rng: &mut ChaCha8Rng) -> Vec<u8> {
    let mut out = bytes.to_vec();
    for _ in 0..rng.random_range(1..=4) {
        if out.is_empty() {
            out.push(rng.random());
            continue;
        }
        let at = rng.random_range(0..out.len());
        match rng.random_range(0..5) {
            0 => out[at] = rng.random(),
            1 => out.truncate(at),
            2 => {
                let end = (at + rng.random_range(1..64)).min(out.len());
                let copy = out[at..end].to_vec();
                out.splice(at..at, copy);
            }
            3 => {
                let run = vec![0xff; rng.random_range(1..12)];
                out.splice(at..at, run);
            }
            _ => {
                let from = rng.random_range(0..out.len());
                let end = (from + rng.random_range(1..32)).min(out.len());
                let copy = out[from..end].to_vec();
                let to = (at + copy.len()).min(out.len());
                out.splice(at..to, copy);
            }
        }
    }
    out
}

/// One measurement at a time: the allocation counter is the process's.
/// Runs `run` on this thread and returns its result with the most bytes it held allocated at
/// once (this thread's allocations alone).
pub fn peak_allocation<T>(run: impl FnOnce() -> T) -> (T, usize) {
    IN_USE.with(|in_use| in_use.set(0));
    PEAK.with(|peak| peak.set(0));
    MEASURING.with(|measuring| measuring.set(true));
    let result = run();
    MEASURING.with(|measuring| measuring.set(false));
    (result, PEAK.with(Cell::get) as usize)
}

/// Runs `decode` on mutations of `valid` for the test's time: no panic, and at most `bound`
/// bytes allocated beyond the input at any moment. The cases tried and how many decoded.
pub fn fuzz(valid: &[u8], bound: usize, mut decode: impl FnMut(&[u8]) -> bool) -> (usize, usize) {
    let mut rng = ChaCha8Rng::seed_from_u64(17);
    let deadline = Instant::now() + seconds();
    let (mut cases, mut decoded) = (0, 0);
    while Instant::now() < deadline {
        let input = mutate(valid, &mut rng);
        let (outcome, peak) = peak_allocation(|| {
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| decode(&input)))
        });
        match outcome {
            Ok(ok) => decoded += usize::from(ok),
            Err(panic) => {
                eprintln!("case {cases} panicked ({} bytes)", input.len());
                std::fs::write(std::env::temp_dir().join("rtrl-fuzz-case"), &input).ok();
                std::panic::resume_unwind(panic);
            }
        }
        if peak > bound + 8 * input.len() {
            std::fs::write(std::env::temp_dir().join("rtrl-fuzz-case"), &input).ok();
        }
        assert!(
            peak <= bound + 8 * input.len(),
            "case {cases} ({} bytes) allocated {} KiB at its peak",
            input.len(),
            peak >> 10
        );
        cases += 1;
    }
    (cases, decoded)
}

#[test]
fn another_threads_allocations_do_not_count() {
    let (started, stop) = (std::sync::Barrier::new(2), std::sync::Barrier::new(2));
    std::thread::scope(|scope| {
        scope.spawn(|| {
            started.wait();
            let big = vec![1u8; 64 << 20];
            stop.wait();
            drop(big);
        });
        let (small, peak) = peak_allocation(|| {
            started.wait();
            let small = vec![0u8; 1000];
            stop.wait();
            small
        });
        assert_eq!(small.len(), 1000);
        assert!((1000..64 << 10).contains(&peak), "{peak} bytes counted");
    });
}
