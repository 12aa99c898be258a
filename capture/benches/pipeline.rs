//! `cargo bench -p capture`: the lidar on a 958×488 frame, a 4×64×64 stack update, and window
//! capture of a real 958×488 window via xcap and via the MIT-SHM fast path (needs DISPLAY,
//! e.g. Xvfb + a window manager; skipped with a note otherwise).

use std::hint::black_box;
use std::path::Path;
use std::time::Instant;

use capture::{CaptureMethod, Frame, FrameStack, Lidar, LidarConfig, WindowCapture};
use criterion::{Criterion, criterion_group, criterion_main};

/// Screenshot + lidar of the reference system, milliseconds.
const REFERENCE_MS: f64 = 24.9;

/// A frame of the synthetic world captured from the `rtrl sim` window (committed test data).
fn sim_frame() -> Frame {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/data/sim-classic/000003.png");
    Frame::load_png(&path).expect("committed test frame")
}

/// `frame` scaled to `width`×`height` by nearest neighbour (a realistic smaller window).
fn scaled(frame: &Frame, width: u32, height: u32) -> Frame {
    let mut rgba = Vec::with_capacity(4 * (width * height) as usize);
    for row in 0..height {
        for column in 0..width {
            let pixel = frame
                .pixel(
                    row * frame.height() / height,
                    column * frame.width() / width,
                )
                .expect("inside");
            rgba.extend_from_slice(&pixel);
        }
    }
    Frame::from_rgba(width, height, rgba, Instant::now()).expect("sized")
}

fn lidar(c: &mut Criterion) {
    let frame = sim_frame();
    let lidar = Lidar::new(LidarConfig::default(), 958, 488).unwrap();
    let mut scan = [0.0; 19];
    c.bench_function("lidar 958x488", |b| {
        b.iter(|| {
            lidar
                .scan_rgba(black_box(frame.rgba()), 958, 488, &mut scan)
                .unwrap()
        })
    });
}

fn stack(c: &mut Criterion) {
    let frame = sim_frame();
    for (width, height) in [(256, 128), (958, 488)] {
        let source = scaled(&frame, width, height);
        let mut stack = FrameStack::new(width as usize, height as usize, 64, 4);
        stack.reset(&source);
        c.bench_function(
            &format!("stack update 4x64x64 from {width}x{height}"),
            |b| b.iter(|| stack.push(black_box(&source))),
        );
    }
}

fn window_capture(c: &mut Criterion) {
    if std::env::var_os("DISPLAY").is_none() {
        println!("window capture: skipped (no DISPLAY; run under Xvfb + a window manager)");
        return;
    }
    let frame = sim_frame();
    let pixels: Vec<u32> = frame
        .rgba()
        .chunks_exact(4)
        .map(|p| u32::from_be_bytes([0, p[0], p[1], p[2]]))
        .collect();
    let title = "rtrl-capture-bench";
    let mut window = minifb::Window::new(title, 958, 488, minifb::WindowOptions::default())
        .expect("open the bench window");
    for _ in 0..10 {
        window.update_with_buffer(&pixels, 958, 488).expect("draw");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    let lidar = Lidar::new(LidarConfig::default(), 958, 488).unwrap();
    for (method, name) in [(CaptureMethod::Xcap, "xcap"), (CaptureMethod::Shm, "shm")] {
        let mut capture =
            WindowCapture::open(title, Some((958, 488)), method).expect("the bench window");
        c.bench_function(&format!("window capture 958x488 {name}"), |b| {
            b.iter(|| black_box(capture.capture().unwrap()))
        });
        // Screenshot + lidar, as the reference system measures it: the median of 200.
        let mut scan = [0.0; 19];
        let mut times: Vec<f64> = (0..200)
            .map(|_| {
                let started = Instant::now();
                let frame = capture.capture().unwrap();
                lidar.scan_rgba(frame.rgba(), 958, 488, &mut scan).unwrap();
                started.elapsed().as_secs_f64() * 1e3
            })
            .collect();
        times.sort_by(f64::total_cmp);
        let median = times[times.len() / 2];
        println!(
            "screenshot + lidar via {name}: median {median:.2} ms; reference {REFERENCE_MS} ms: {:.1}x faster",
            REFERENCE_MS / median
        );
        window.update();
    }
}

criterion_group!(benches, lidar, stack, window_capture);
criterion_main!(benches);
