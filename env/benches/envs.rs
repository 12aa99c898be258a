//! `cargo bench -p agent`: steps per second of the synthetic env (lidar and images), the same
//! with random delays, and the pendulum. The autopilot drives, so episodes run whole laps;
//! resets are part of the figure.

use std::hint::black_box;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use env::sim::RacingSettings;
use env::{DelayConfig, DelayedEnv, Env, Pendulum, Pipeline, SimConfig, SimEnv};
use tracks::Autopilot;

fn sim_env(pipeline: Pipeline, action_delay: usize) -> SimEnv {
    let settings = RacingSettings {
        pipeline,
        ..RacingSettings::default()
    };
    let config = SimConfig {
        action_delay,
        ..SimConfig::default()
    };
    SimEnv::new(&config, &settings, 0).expect("the built-in track")
}

fn sim(c: &mut Criterion) {
    let mut group = c.benchmark_group("SimEnv");
    group.throughput(Throughput::Elements(1));
    for pipeline in [Pipeline::Lidar, Pipeline::Images] {
        let mut env = sim_env(pipeline, 1);
        let pilot = Autopilot::new(env.world());
        env.reset(Some(0)).unwrap();
        println!("SimEnv {pipeline:?}: {}", env.observation_space());
        group.bench_function(format!("{pipeline:?} step 256x128"), |b| {
            b.iter(|| {
                let action = pilot.act(env.world()).to_array();
                let step = env.step(&action).unwrap();
                if step.done() {
                    env.reset(None).unwrap();
                }
                black_box(step.reward)
            })
        });
    }
    let mut delayed = DelayedEnv::new(sim_env(Pipeline::Lidar, 0), DelayConfig::default(), 0)
        .expect("valid delays");
    let pilot = Autopilot::new(delayed.inner().world());
    delayed.reset(Some(0)).unwrap();
    group.bench_function("Lidar step with WiFi delays", |b| {
        b.iter(|| {
            let action = pilot.act(delayed.inner().world()).to_array();
            let step = delayed.step(&action).unwrap();
            if step.done() {
                delayed.reset(None).unwrap();
            }
            black_box(step.reward)
        })
    });
    group.finish();
}

fn pendulum(c: &mut Criterion) {
    let mut env = Pendulum::new(200, 0);
    env.reset(Some(0)).unwrap();
    let mut group = c.benchmark_group("Pendulum");
    group.throughput(Throughput::Elements(1));
    group.bench_function("step", |b| {
        b.iter(|| {
            let step = env.step(&[0.5]).unwrap();
            if step.done() {
                env.reset(None).unwrap();
            }
            black_box(step.reward)
        })
    });
    group.finish();
}

criterion_group!(benches, sim, pendulum);
criterion_main!(benches);
