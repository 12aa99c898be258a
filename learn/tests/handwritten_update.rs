//! SAC's hand-written MLP update (`learn/src/mlp_sac.rs`) against the same update through
//! libtorch's autograd: from the same networks, with the same batches and the same random
//! draws, every parameter, target, Adam moment and α stays equal to float precision over a
//! run of updates — for the twins, Huber's loss, REDQ's ensemble, a learned α, clipped
//! gradients and three hidden layers of unequal widths.
//!
//! One test function: libtorch's random generator is global, and both learners draw from it.

use learn::{Batch, LearnerConfig, ObservationBatch, PhaseClock, Sac, UpdateReport};
use policy::InputShape;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::collections::HashMap;
use tch::{Device, Kind, Tensor};

const STATES: i64 = 11;
const ACTIONS: i64 = 3;
const ROWS: i64 = 64;
const UPDATES: usize = 30;

/// A batch with rewards up to a finish bonus's scale and some terminal steps.
fn batch(seed: i64) -> Batch {
    tch::manual_seed(seed);
    let floats = |shape: &[i64]| Tensor::randn(shape, (Kind::Float, Device::Cpu));
    let rewards = floats(&[ROWS]) * 3.0
        + Tensor::rand([ROWS], (Kind::Float, Device::Cpu))
            .ge(0.9)
            .to_kind(Kind::Float)
            * 100.0;
    Batch {
        observations: ObservationBatch {
            floats: floats(&[ROWS, STATES]),
            images: None,
        },
        actions: floats(&[ROWS, ACTIONS]).tanh(),
        rewards,
        next_observations: ObservationBatch {
            floats: floats(&[ROWS, STATES]),
            images: None,
        },
        terminals: Tensor::rand([ROWS], (Kind::Float, Device::Cpu))
            .ge(0.8)
            .to_kind(Kind::Float),
    }
}

fn learner(config: &LearnerConfig, handwritten: bool) -> Sac {
    tch::manual_seed(7);
    let config = LearnerConfig {
        handwritten_update: handwritten,
        ..config.clone()
    };
    Sac::new(
        InputShape::floats(STATES as usize),
        ACTIONS as usize,
        config,
        Device::Cpu,
    )
    .expect("a learner")
}

/// The largest difference between two learners' states, relative to the values' scale, and
/// the name where it is.
fn largest_gap(ours: &Sac, reference: &Sac) -> (f64, String) {
    use learn::Learner;
    let reference: HashMap<String, Tensor> = reference.state().into_iter().collect();
    let mut worst = (0.0, String::new());
    for (name, value) in ours.state() {
        let other = &reference[&name];
        let scale = other.abs().max().double_value(&[]).max(1e-3);
        let gap = (&value - other).abs().max().double_value(&[]) / scale;
        if gap > worst.0 {
            worst = (gap, name);
        }
    }
    worst
}

fn assert_close(ours: &UpdateReport, reference: &UpdateReport, case: &str, update: usize) {
    let pairs = [
        ("critic loss", ours.critic_loss, reference.critic_loss),
        ("actor loss", ours.actor_loss, reference.actor_loss),
        ("alpha", ours.alpha, reference.alpha),
        ("entropy", ours.entropy, reference.entropy),
    ];
    for (what, a, b) in pairs {
        assert!(
            (a - b).abs() <= 1e-4 * b.abs().max(1.0),
            "{case}, update {update}: {what} {a} against libtorch's {b}"
        );
    }
}

#[test]
fn the_handwritten_update_is_libtorchs_step_for_step() {
    tch::set_num_threads(1);
    let base = LearnerConfig {
        hidden: vec![32, 32],
        batch_size: ROWS as usize,
        ..LearnerConfig::default()
    };
    let cases = [
        ("twin critics", base.clone()),
        (
            "the squared loss",
            LearnerConfig {
                huber_delta: f64::INFINITY,
                ..base.clone()
            },
        ),
        (
            "Huber's loss at δ = 1, three unequal hidden layers",
            LearnerConfig {
                huber_delta: 1.0,
                hidden: vec![40, 24, 16],
                ..base.clone()
            },
        ),
        (
            "REDQ, 5 critics, random pairs",
            LearnerConfig {
                critics: 5,
                target_critics: 2,
                ..base.clone()
            },
        ),
        (
            "a learned α, clipped gradients",
            LearnerConfig {
                learn_alpha: true,
                max_grad_norm: Some(0.5),
                learning_rate: 1e-3,
                ..base.clone()
            },
        ),
    ];
    for (case, config) in cases {
        let mut ours = learner(&config, true);
        let mut reference = learner(&config, false);
        let (mut our_rng, mut reference_rng) =
            (ChaCha8Rng::seed_from_u64(3), ChaCha8Rng::seed_from_u64(3));
        for update in 0..UPDATES {
            let batch = batch(100 + update as i64);
            tch::manual_seed(update as i64);
            let our_report = ours.update_on(&batch, &mut our_rng, &mut PhaseClock::off());
            tch::manual_seed(update as i64);
            let reference_report =
                reference.update_on(&batch, &mut reference_rng, &mut PhaseClock::off());
            assert_close(&our_report, &reference_report, case, update);
            let (gap, name) = largest_gap(&ours, &reference);
            assert!(
                gap < 1e-4,
                "{case}, update {update}: {name} differs by {gap:.2e}"
            );
        }
        let start = learner(&config, false);
        let (travelled, _) = largest_gap(&reference, &start);
        assert!(
            travelled > 1e-3,
            "{case}: {UPDATES} updates move the networks ({travelled})"
        );
    }
}
