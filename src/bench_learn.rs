//! `rtrl bench --learn`: replay-memory sampling, inference on one observation (the libtorch
//! actor and the pure-Rust `policy` beside it), SAC updates (lidar MLP and image CNN) and DCAC
//! updates (K = 4).

use std::collections::HashMap;
use std::time::Instant;

use anyhow::Context;
use clap::ValueEnum;
use env::{Delays, ImageShape, Observation, ObservationSpace};
use learn::{Algorithm, LearnerConfig, PhaseClock, ReplayMemory, Transition, build_learner};
use policy::{InputShape, Policy, PolicyShape, Weights};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::json;

use crate::bench::UpdateKind;
use crate::bench_floor::{Product, time_products, update_products};
use crate::config::Config;

/// Times the updates of `kinds` (every kind when empty).
pub fn run(
    config: &Config,
    updates: usize,
    kinds: &[UpdateKind],
    json: bool,
) -> anyhow::Result<()> {
    const ACTION: usize = 3;
    const WINDOW: usize = 4;
    let device = config.device.resolve().context("choosing the device")?;
    // The lidar observation (83 floats); for DCAC plus a delayed env's 4-action buffer and
    // one-hot ω and κ, as DelayedEnv lays it out; the image observation of SimEnv.
    let lidar = ObservationSpace::floats(&[("speed", 1), ("lidar", 76), ("actions", 6)]);
    let delayed = lidar
        .clone()
        .and("actions", WINDOW * ACTION)
        .and("omega", 3)
        .and("kappa", 4);
    let images = ObservationSpace::floats(&[("speed", 1), ("gear", 1), ("rpm", 1), ("actions", 6)])
        .with_images(ImageShape { depth: 4, side: 64 });
    // The same settings as benches/update_pytorch.py: fixed α = 1.
    let base = LearnerConfig {
        alpha: 1.0,
        learn_alpha: false,
        ..LearnerConfig::default()
    };
    let cnn_updates = (updates / 100).max(3);
    // REDQ: SAC with an ensemble of 10 critics, each target the minimum of a random pair.
    let (twin, redq) = ((2, 2), (10, 2));
    // SAC's MLP update runs hand-written (learn/src/mlp_sac.rs); "sac-autograd" is the same
    // update through libtorch's autograd, for comparison.
    let rows = [
        (
            UpdateKind::SacAutograd,
            Algorithm::Sac,
            lidar.clone(),
            updates,
            twin,
            false,
        ),
        (
            UpdateKind::Sac,
            Algorithm::Sac,
            lidar.clone(),
            updates,
            twin,
            true,
        ),
        (UpdateKind::Redq, Algorithm::Sac, lidar, updates, redq, true),
        (
            UpdateKind::Dcac,
            Algorithm::Dcac,
            delayed,
            updates,
            twin,
            true,
        ),
        (
            UpdateKind::SacCnn,
            Algorithm::Sac,
            images,
            cnn_updates,
            twin,
            true,
        ),
    ];
    for (kind, algorithm, space, updates, (critics, target_critics), handwritten_update) in rows {
        if !kinds.is_empty() && !kinds.contains(&kind) {
            continue;
        }
        let name = kind.to_possible_value().expect("every kind named");
        let name = name.get_name();
        tch::manual_seed(config.seed as i64);
        let learner_config = LearnerConfig {
            algorithm,
            critics,
            target_critics,
            handwritten_update,
            ..base.clone()
        };
        let (batch, hidden) = (learner_config.batch_size, learner_config.hidden.clone());
        let mut learner = build_learner(&space, ACTION, learner_config.clone(), device)?;
        let memory = random_memory(&space, ACTION, config.seed);
        let mut rng = ChaCha8Rng::seed_from_u64(config.seed + 1);
        let samples = 200;
        let started = Instant::now();
        for _ in 0..samples {
            memory.sample(batch, &mut rng, device);
        }
        let sample_us = started.elapsed().as_secs_f64() * 1e6 / f64::from(samples);
        // Inference as the real-time loop does it: one observation, the policy's mode.
        let observation = random_observation(&space, &mut rng);
        let acts = 200;
        let started = Instant::now();
        for _ in 0..acts {
            learner.act(&observation, true);
        }
        let act_us = started.elapsed().as_secs_f64() * 1e6 / f64::from(acts);
        // The same actor through the pure-Rust policy, as `rtrl run` and workers act.
        let policy = pure_rust_policy(&*learner, &space, ACTION)?;
        let started = Instant::now();
        for _ in 0..acts {
            policy.act(&observation);
        }
        let policy_act_us = started.elapsed().as_secs_f64() * 1e6 / f64::from(acts);
        for _ in 0..updates.min(20) {
            learner.update(&memory, &mut rng);
        }
        let window = if algorithm == Algorithm::Dcac {
            WINDOW
        } else {
            1
        };
        // The update's matrix products alone (the MLP networks'; the CNN has its convolutions).
        let products = space.images.is_none().then(|| {
            update_products(
                &learner_config,
                space.float_len() as i64,
                ACTION as i64,
                window as i64,
            )
        });
        // The updates and the floor's products take turns, in rounds, so that both see the
        // same machine: a shared VM's speed drifts by a third within a minute.
        const ROUNDS: usize = 10;
        let (mut update_seconds, mut floor_seconds) = (0.0, 0.0);
        for round in 0..ROUNDS {
            let block = updates * (round + 1) / ROUNDS - updates * round / ROUNDS;
            let started = Instant::now();
            for _ in 0..block {
                learner.update(&memory, &mut rng);
            }
            update_seconds += started.elapsed().as_secs_f64();
            if let Some(products) = &products {
                floor_seconds += time_products(products, device, 2);
            }
        }
        let per_second = updates as f64 / update_seconds;
        let floor = products.map(|products| {
            let gigaflops = products.iter().map(Product::flops).sum::<f64>() / 1e9;
            let seconds = floor_seconds / ROUNDS as f64;
            (1.0 / seconds, products.len(), gigaflops / seconds)
        });
        let mut clock = PhaseClock::on(device);
        let timed = updates.min(200);
        for _ in 0..timed {
            clock.restart();
            learner.update_timed(&memory, &mut rng, &mut clock);
        }
        let phases_us: Vec<(&str, f64)> = clock
            .phases()
            .iter()
            .map(|(phase, total)| (*phase, total.as_secs_f64() * 1e6 / timed as f64))
            .collect();
        if json {
            println!(
                "{}",
                json!({"learn": name, "observation": space.to_string(), "action": ACTION,
                       "window": window, "batch": batch, "hidden": hidden, "critics": critics,
                       "device": format!("{device:?}"), "updates": updates,
                       "updates_per_second": per_second, "sample_us": sample_us,
                       "act_us": act_us, "policy_act_us": policy_act_us,
                       "memory_bytes_per_step": memory.memory_bytes() / MEMORY_STEPS,
                       "floor_updates_per_second": floor.map(|(per_second, _, _)| per_second),
                       "floor_gflops": floor.map(|(_, _, gflops)| gflops),
                       "floor_ratio": floor.map(|(floor, _, _)| floor / per_second),
                       "phases_us": phases_us.iter().map(|(phase, us)| (phase.to_string(), json!(us)))
                           .collect::<serde_json::Map<_, _>>()})
            );
        } else {
            println!(
                "{name} update ({space} → {hidden:?}, {critics} critics, batch {batch}, window \
                 {window}) on {device:?}: {per_second:.1} updates/s; sampling a batch \
                 {sample_us:.0} µs; acting {act_us:.0} µs (libtorch), {policy_act_us:.0} µs \
                 (policy); memory {} bytes a step",
                memory.memory_bytes() / MEMORY_STEPS
            );
            if let Some((floor, products, gflops)) = floor {
                println!(
                    "  its {products} matrix products alone ({gflops:.0} GFLOP/s): {floor:.0} \
                     updates/s, the update {:.2}× that",
                    floor / per_second
                );
            }
            let total: f64 = phases_us.iter().map(|(_, us)| us).sum();
            let breakdown: Vec<String> = phases_us
                .iter()
                .map(|(phase, us)| format!("{phase} {us:.0} µs ({:.0} %)", 100.0 * us / total))
                .collect();
            println!("  one update, {total:.0} µs: {}", breakdown.join(", "));
        }
    }
    Ok(())
}

/// The learner's actor as a pure-Rust [`Policy`].
fn pure_rust_policy(
    learner: &dyn learn::Learner,
    space: &ObservationSpace,
    action_dim: usize,
) -> anyhow::Result<Policy> {
    let config = learner.config();
    let shape = PolicyShape {
        observation_dim: space.float_len(),
        images: space.images,
        action_dim,
        hidden: config.hidden.clone(),
        cnn: config.cnn.clone(),
    };
    let weights: HashMap<String, Weights> = remote::weights::from_tensors(&learner.policy_state())
        .into_iter()
        .collect();
    Ok(Policy::from_weights(shape, &weights)?)
}

/// Steps in the memories `rtrl bench --learn` samples from.
const MEMORY_STEPS: usize = 10_000;

fn random_floats(rng: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(-1.0..1.0)).collect()
}

/// A random observation of `space`; its image stack is one random frame repeated, as at a
/// reset.
fn random_observation(space: &ObservationSpace, rng: &mut ChaCha8Rng) -> Observation {
    Observation {
        floats: random_floats(rng, space.float_len()),
        images: space.images.map(|shape| {
            let frame: Vec<u8> = (0..shape.side * shape.side).map(|_| rng.random()).collect();
            frame.repeat(shape.depth)
        }),
    }
}

/// The observation after `previous`: new floats, the stack moved on by one random frame.
fn next_observation(
    space: &ObservationSpace,
    rng: &mut ChaCha8Rng,
    previous: &Observation,
) -> Observation {
    let fresh = random_observation(space, rng);
    let images = previous
        .images
        .as_ref()
        .zip(space.images)
        .map(|(stack, shape)| {
            let frame_len = shape.side * shape.side;
            [
                &stack[frame_len..],
                &fresh.images.as_ref().expect("a stack")[..frame_len],
            ]
            .concat()
        });
    Observation {
        floats: fresh.floats,
        images,
    }
}

/// [`MEMORY_STEPS`] random steps in episodes of 200, with random delays; image stacks move on
/// by one random frame a step, as an env's do.
fn random_memory(space: &ObservationSpace, action_dim: usize, seed: u64) -> ReplayMemory {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut memory = ReplayMemory::new(MEMORY_STEPS, InputShape::from(space), action_dim);
    let mut observation = random_observation(space, &mut rng);
    for k in 0..MEMORY_STEPS {
        let action = random_floats(&mut rng, action_dim);
        let next = next_observation(space, &mut rng, &observation);
        let delays = Delays {
            omega: rng.random_range(0..=2),
            alpha: rng.random_range(1..=3),
            kappa: 0,
        };
        let end = k % 200 == 199;
        memory.push(&Transition {
            observation: &observation,
            action: &action,
            reward: f64::from(action[0]),
            next_observation: &next,
            terminal: false,
            end,
            delays: Some(delays),
        });
        observation = if end {
            random_observation(space, &mut rng)
        } else {
            next
        };
    }
    memory
}
