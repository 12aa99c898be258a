//! `cargo bench -p tracks`: full-frame render at the two sizes that matter, the sparse path a
//! lidar uses, and physics steps. Each prints its time; throughput is in elements/s.

use std::hint::black_box;
use std::sync::Arc;

use control::Action;
use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use tracks::render::{Appearance, Camera, Raster, Renderer};
use tracks::{Autopilot, CarParams, Track, World};

/// A world 6 s into an autopilot lap of `classic`: mid-track, at speed.
fn world_at_speed() -> (Arc<Track>, World) {
    let track = Arc::new(tracks::find("classic").expect("built-in track"));
    let mut world = World::new(track.clone(), CarParams::default());
    let pilot = Autopilot::new(&world);
    for _ in 0..120 {
        let action = pilot.act(&world);
        world.advance(action, 0.05);
    }
    (track, world)
}

fn render(c: &mut Criterion) {
    let (track, world) = world_at_speed();
    let raster = Arc::new(Raster::new(&track));
    let mut group = c.benchmark_group("render");
    group.throughput(Throughput::Elements(1));
    for (width, height) in [(958, 488), (256, 128)] {
        let renderer = Renderer::new(
            &track,
            raster.clone(),
            width,
            height,
            Camera::default(),
            Appearance::default(),
        );
        let mut frame = vec![0u8; 4 * width * height];
        group.bench_function(format!("full frame {width}x{height}"), |b| {
            b.iter(|| renderer.render(black_box(world.pose()), &mut frame))
        });
    }
    // The lidar's reads: 19 beams from (44/49·h, w/2) at 90°…270°, from 20 px
    // out, one pixel a step until a black pixel or the edge.
    let renderer = Renderer::new(
        &track,
        raster,
        958,
        488,
        Camera::default(),
        Appearance::default(),
    );
    let view = renderer.view(world.pose());
    let mut pixels_read = 0u64;
    let lidar = |count: &mut u64| {
        let (origin_row, origin_column) = (488.0 * 44.0 / 49.0, 958.0 / 2.0);
        let mut total = 0.0;
        for beam in 0..19 {
            let angle = (90.0f64 + 10.0 * beam as f64).to_radians();
            let mut d = 20.0;
            loop {
                let row = origin_row + d * angle.cos();
                let column = origin_column + d * angle.sin();
                if row < 0.0 || column < 0.0 || row >= 488.0 || column >= 958.0 {
                    break;
                }
                *count += 1;
                let p = view.pixel(row as usize, column as usize);
                if p[0] < 55 && p[1] < 55 && p[2] < 55 {
                    break;
                }
                d += 1.0;
            }
            total += d;
        }
        total
    };
    lidar(&mut pixels_read);
    println!("sparse lidar path reads {pixels_read} pixels of a 958x488 frame");
    group.bench_function("sparse lidar pixels 958x488", |b| {
        b.iter(|| black_box(lidar(&mut 0)))
    });
    group.finish();
}

fn physics(c: &mut Criterion) {
    let (_, mut world) = world_at_speed();
    let action = Action::new(1.0, 0.0, 0.1);
    let mut group = c.benchmark_group("physics");
    group.throughput(Throughput::Elements(1000));
    group.bench_function("1000 physics steps", |b| {
        b.iter(|| {
            let mut probe = world.clone();
            for _ in 0..1000 {
                probe.physics_step(black_box(action));
            }
            black_box(probe.state().speed)
        })
    });
    group.finish();
    world.reset();
}

criterion_group!(benches, render, physics);
criterion_main!(benches);
