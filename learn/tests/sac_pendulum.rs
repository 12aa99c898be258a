//! SAC on the pendulum: it learns the swing-up within 20,000 seeded steps on CPU (REDQ's
//! ensemble within 8,000), and a run resumed from a checkpoint continues exactly as the
//! uninterrupted run.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::sync::Mutex;
use std::sync::atomic::AtomicBool;

use env::{Env, Pendulum};
use learn::{
    Learner, LearnerConfig, Sac, TrainConfig, TrainEvent, Trainer, evaluate,
    run_folder::POLICY_FILE,
};
use policy::{InputShape, PolicyFile};
use tch::{Device, Tensor};

/// libtorch's random generator is one per process: the tests take turns.
static TORCH_RNG: Mutex<()> = Mutex::new(());

/// The pendulum's learner settings with these hidden layers.
fn pendulum_config(hidden: Vec<i64>) -> LearnerConfig {
    LearnerConfig {
        // One time scale: the pendulum's critics and actor learn at the same rate.
        learning_rate: 1e-3,
        actor_learning_rate: Some(1e-3),
        reward_scale: 1.0,
        alpha: 0.2,
        learn_alpha: true,
        hidden,
        ..LearnerConfig::default()
    }
}

/// Fresh, seeded networks.
fn sac(config: LearnerConfig) -> Box<dyn Learner> {
    tch::manual_seed(7);
    let env = Pendulum::new(200, 0);
    Box::new(
        Sac::new(
            InputShape::from(&env.observation_space()),
            env.action_space().dim,
            config,
            Device::Cpu,
        )
        .unwrap(),
    )
}

fn trainer(dir: &Path, learner: LearnerConfig, config: &TrainConfig) -> Trainer<Pendulum> {
    Trainer::new(
        Pendulum::new(200, 1),
        Pendulum::new(200, 2),
        sac(learner),
        config.clone(),
        1,
        dir,
        BTreeMap::from([("note".to_string(), "test".to_string())]),
    )
    .unwrap()
}

/// Trains `learner` for `steps` and asserts that the saved policy swings the pendulum up.
fn swings_up(learner: LearnerConfig, steps: usize) {
    let _turn = TORCH_RNG.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let config = TrainConfig {
        steps,
        start_steps: 1_000,
        eval_every: 1_000_000,
        // One update a step, as the pendulum was tuned.
        updates_per_step: 1.0,
        ..TrainConfig::default()
    };
    let mut trainer = trainer(dir.path(), learner, &config);
    let mut returns = Vec::new();
    trainer
        .run(&AtomicBool::new(false), |event| {
            if let TrainEvent::Episode(episode) = event {
                returns.push(episode.episode_return);
            }
        })
        .unwrap();
    assert_eq!(returns.len(), steps / 200, "200-step episodes");
    // The saved policy, loaded on its own without libtorch, drives the evaluation.
    let file = PolicyFile::read(&dir.path().join(POLICY_FILE)).unwrap();
    assert_eq!(file.metadata("note").unwrap(), "test");
    let policy = file.policy;
    let mut evaluation = Pendulum::new(200, 99);
    let mean: f64 = (0..10)
        .map(|k| {
            evaluate(&mut evaluation, |o| policy.act(o), Some(100 + k))
                .unwrap()
                .report
                .episode_return
        })
        .sum::<f64>()
        / 10.0;
    let first: f64 = returns[..5].iter().sum::<f64>() / 5.0;
    eprintln!("pendulum: first episodes {first:.0}, evaluation mean {mean:.0}");
    assert!(
        mean >= -300.0,
        "mean evaluation return {mean:.0} (random play ≈ {first:.0})"
    );
}

#[test]
fn sac_swings_the_pendulum_up_within_20000_steps() {
    swings_up(pendulum_config(vec![64, 64]), 20_000);
}

/// REDQ's ensemble (5 critics here, to keep the test short), each target the minimum of a
/// random pair.
#[test]
fn redq_swings_the_pendulum_up_within_8000_steps() {
    let redq = LearnerConfig {
        critics: 5,
        target_critics: 2,
        ..pendulum_config(vec![64, 64])
    };
    swings_up(redq, 8_000);
}

fn state(trainer: &Trainer<Pendulum>) -> HashMap<String, Tensor> {
    trainer.learner().state().into_iter().collect()
}

#[test]
fn a_resumed_run_makes_exactly_the_updates_of_the_uninterrupted_one() {
    let _turn = TORCH_RNG.lock().unwrap_or_else(|e| e.into_inner());
    let config = |steps| TrainConfig {
        steps,
        start_steps: 100,
        checkpoint_every: 400,
        eval_every: 1_000_000,
        ..TrainConfig::default()
    };
    let straight = tempfile::tempdir().unwrap();
    let mut whole = trainer(straight.path(), pendulum_config(vec![32, 32]), &config(600));
    whole.run(&AtomicBool::new(false), |_| {}).unwrap();

    let interrupted = tempfile::tempdir().unwrap();
    let mut first = trainer(
        interrupted.path(),
        pendulum_config(vec![32, 32]),
        &config(400),
    );
    first.run(&AtomicBool::new(false), |_| {}).unwrap();
    assert_eq!(first.counters().env_steps, 400);
    drop(first);
    let mut resumed = trainer(
        interrupted.path(),
        pendulum_config(vec![32, 32]),
        &config(600),
    )
    .resume()
    .unwrap();
    let per_step = TrainConfig::default().updates_per_step;
    assert_eq!(resumed.counters().updates, (300.0 * per_step) as u64);
    resumed.run(&AtomicBool::new(false), |_| {}).unwrap();

    let (a, b) = (state(&whole), state(&resumed));
    assert_eq!(a.len(), b.len());
    assert_eq!(resumed.counters().updates, whole.counters().updates);
    for (name, tensor) in &a {
        assert!(tensor.equal(&b[name]), "{name} differs after resuming");
    }

    // Another network shape, and a damaged file, are refused with the reason.
    let wrong = trainer(interrupted.path(), pendulum_config(vec![16]), &config(600)).resume();
    let message = wrong.err().unwrap().to_string();
    assert!(message.contains("hidden layers [32, 32]"), "{message}");
    let ensemble = LearnerConfig {
        critics: 10,
        target_critics: 2,
        ..pendulum_config(vec![32, 32])
    };
    let wrong = trainer(interrupted.path(), ensemble, &config(600)).resume();
    let message = wrong.err().unwrap().to_string();
    assert!(
        message.contains("and 2 critics, this config Sac with [32, 32] and 10"),
        "{message}"
    );
    let learner = interrupted.path().join("checkpoint/learner.safetensors");
    let bytes = std::fs::read(&learner).unwrap();
    std::fs::write(&learner, &bytes[..bytes.len() - 100]).unwrap();
    let corrupt = trainer(
        interrupted.path(),
        pendulum_config(vec![32, 32]),
        &config(600),
    )
    .resume();
    let message = corrupt.err().unwrap().to_string();
    assert!(message.contains("truncated or corrupt"), "{message}");
}

/// Copies the files of the folder `from` into the (new) folder `to`.
fn copy_folder(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        std::fs::copy(entry.path(), to.join(entry.file_name())).unwrap();
    }
}

#[test]
fn a_checkpoint_cut_off_anywhere_leaves_a_whole_set_to_resume_from() {
    let _turn = TORCH_RNG.lock().unwrap_or_else(|e| e.into_inner());
    let config = |steps| TrainConfig {
        steps,
        start_steps: 100,
        checkpoint_every: 10_000,
        eval_every: 1_000_000,
        ..TrainConfig::default()
    };
    let run = tempfile::tempdir().unwrap();
    let sets = tempfile::tempdir().unwrap();
    let (at_400, at_600) = (sets.path().join("400"), sets.path().join("600"));
    let mut first = trainer(run.path(), pendulum_config(vec![16]), &config(400));
    first.run(&AtomicBool::new(false), |_| {}).unwrap();
    drop(first);
    copy_folder(&run.path().join("checkpoint"), &at_400);
    let mut second = trainer(run.path(), pendulum_config(vec![16]), &config(600))
        .resume()
        .unwrap();
    second.run(&AtomicBool::new(false), |_| {}).unwrap();
    drop(second);
    copy_folder(&run.path().join("checkpoint"), &at_600);
    let only = |names: &[&str]| {
        for name in ["checkpoint", "checkpoint.next", "checkpoint.previous"] {
            let _ = std::fs::remove_dir_all(run.path().join(name));
        }
        for name in names {
            std::fs::create_dir_all(run.path().join(name)).unwrap();
        }
    };
    let resumed_at = || {
        trainer(run.path(), pendulum_config(vec![16]), &config(800))
            .resume()
            .map(|t| t.counters().env_steps)
    };
    let learner = "learner.safetensors";

    // Cut off while writing the next set: its learner is there, its memory not.
    only(&["checkpoint.next"]);
    copy_folder(&at_400, &run.path().join("checkpoint"));
    std::fs::copy(
        at_600.join(learner),
        run.path().join("checkpoint.next").join(learner),
    )
    .unwrap();
    assert_eq!(resumed_at().unwrap(), 400);

    // Cut off between the renames: the old set moved aside, the new one not yet in place.
    only(&[]);
    copy_folder(&at_400, &run.path().join("checkpoint.previous"));
    copy_folder(&at_600, &run.path().join("checkpoint.next"));
    assert_eq!(resumed_at().unwrap(), 600);

    // What writing the files in place one by one left when cut off after the learner: a
    // checkpoint no run can continue. Saves no longer leave it; resuming still refuses it.
    only(&[]);
    copy_folder(&at_400, &run.path().join("checkpoint"));
    std::fs::copy(
        at_600.join(learner),
        run.path().join("checkpoint").join(learner),
    )
    .unwrap();
    let message = resumed_at().err().unwrap().to_string();
    assert!(
        message.contains("the checkpoint is from two runs"),
        "{message}"
    );
}

#[test]
fn networks_that_diverged_are_never_checkpointed() {
    let _turn = TORCH_RNG.lock().unwrap_or_else(|e| e.into_inner());
    let config = TrainConfig {
        steps: 200,
        start_steps: 100,
        eval_every: 1_000_000,
        ..TrainConfig::default()
    };
    let run = tempfile::tempdir().unwrap();
    let mut trainer = trainer(run.path(), pendulum_config(vec![16]), &config);
    trainer.run(&AtomicBool::new(false), |_| {}).unwrap();
    let saved = std::fs::read(run.path().join("checkpoint/learner.safetensors")).unwrap();
    let (name, weight) = trainer.learner().policy_state().remove(0);
    // The actor's first weight row poisoned in place (the tensor shares the network's storage).
    let _ = tch::no_grad(|| weight.get(0).fill_(f64::NAN));
    let message = trainer.save().unwrap_err().to_string();
    assert!(
        message.contains(&format!(
            "the networks diverged: actor.{name} is not finite"
        )),
        "{message}"
    );
    assert_eq!(
        std::fs::read(run.path().join("checkpoint/learner.safetensors")).unwrap(),
        saved,
        "the last checkpoint is kept"
    );
}
