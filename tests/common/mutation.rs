//! Hostile input for the tests of decoders that take network or file input
//! (`remote/tests/fuzz_wire.rs`, `remote/tests/png_bomb.rs`, `policy/tests/fuzz_policy_file.rs`,
//! `learn/tests/fuzz_checkpoint.rs`): a counting allocator ([`peak_allocation`]) and a seeded
//! mutation fuzzer ([`fuzz`]): valid bytes flipped, cut, repeated and spliced, each case
//! decoded under the counter. Bounded in time (3 s a
//! decoder unless `RTRL_FUZZ_SECONDS` says otherwise) so it runs in every test run.
//! A test binary that includes it counts every allocation of its process.

// Each test binary that includes it uses part of it.
#![allow(dead_code)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The system allocator, counting the bytes in use and their peak.
struct Counting;

static IN_USE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let now = IN_USE.fetch_add(layout.size(), Ordering::Relaxed) + layout.size();
        PEAK.fetch_max(now, Ordering::Relaxed);
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        IN_USE.fetch_sub(layout.size(), Ordering::Relaxed);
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
static ALONE: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn alone() -> std::sync::MutexGuard<'static, ()> {
    ALONE
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// `run`'s result and the most bytes it had allocated at once beyond what was in use before.
pub fn peak_allocation<T>(run: impl FnOnce() -> T) -> (T, usize) {
    let _alone = alone();
    measured(run)
}

fn measured<T>(run: impl FnOnce() -> T) -> (T, usize) {
    let before = IN_USE.load(Ordering::Relaxed);
    PEAK.store(before, Ordering::Relaxed);
    let result = run();
    (result, PEAK.load(Ordering::Relaxed) - before)
}

/// Runs `decode` on mutations of `valid` for the test's time: no panic, and at most `bound`
/// bytes allocated beyond the input at any moment. The cases tried and how many decoded.
pub fn fuzz(valid: &[u8], bound: usize, mut decode: impl FnMut(&[u8]) -> bool) -> (usize, usize) {
    let _alone = ALONE
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner());
    let mut rng = ChaCha8Rng::seed_from_u64(17);
    let deadline = Instant::now() + seconds();
    let (mut cases, mut decoded) = (0, 0);
    while Instant::now() < deadline {
        let input = mutate(valid, &mut rng);
        let (outcome, peak) =
            measured(|| std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| decode(&input))));
        match outcome {
            Ok(ok) => decoded += usize::from(ok),
            Err(panic) => {
                eprintln!("case {cases} panicked ({} bytes)", input.len());
                std::fs::write(std::env::temp_dir().join("rtrl-fuzz-case"), &input).ok();
                std::panic::resume_unwind(panic);
            }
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
