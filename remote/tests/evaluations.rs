//! Remote runs keep their best policy: a worker's every other episode is an evaluation (the
//! deterministic actor of one version, even while newer weights arrive every few steps), sent
//! back with its weights, and the trainer's policy file is the actor of the best of them — the
//! file drives that evaluation again, step for step, to the same return.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};

use env::Env;
use env::sim::{RacingSettings, SimConfig, SimEnv};
use learn::run_folder::POLICY_FILE;
use learn::{
    Algorithm, Evaluation, LearnerConfig, Learning, Score, TrainConfig, TrainEvent, build_learner,
    evaluate,
};
use policy::PolicyFile;
use remote::proto::EpisodeSummary;
use remote::trainer::{TrainerEvent, TrainerSettings};
use remote::worker::{self, WorkerEvent, worker_reset_seed};
use remote::{RemoteConfig, RemoteTrainer, Swap, WorkerSettings, in_process};

const SEED: u64 = 7;

fn sim() -> SimEnv {
    SimEnv::new(&SimConfig::default(), &RacingSettings::default(), SEED).unwrap()
}

/// The return of an evaluation summary, scored as the trainer scores it.
fn score(summary: &EpisodeSummary) -> Score {
    let evaluation = Evaluation {
        report: learn::EpisodeReport {
            episode_return: summary.episode_return,
            finished: summary.finished,
            lap_time: summary.lap_time,
            ..Default::default()
        },
        positions: Vec::new(),
    };
    Score::of(&[evaluation], 0)
}

#[test]
fn the_policy_file_is_the_best_evaluated_actor_and_drives_its_evaluation_again() {
    let dir = tempfile::tempdir().unwrap();
    let mut env = sim();
    let (space, action_dim) = (env.observation_space(), env.action_space().dim);
    // One libtorch thread, as `rtrl train --live` runs its trainer beside the loop.
    tch::set_num_threads(1);
    tch::manual_seed(SEED as i64);
    let learner_config = LearnerConfig {
        algorithm: Algorithm::Sac,
        hidden: vec![32, 32],
        batch_size: 64,
        ..LearnerConfig::default()
    };
    let learner = build_learner(&space, action_dim, learner_config, tch::Device::Cpu).unwrap();
    let train = TrainConfig {
        steps: 3_000,
        start_steps: 300,
        memory_size: 10_000,
        report_every: 100,
        ..TrainConfig::default()
    };
    let learning = Learning::new(
        learner,
        &space,
        action_dim,
        train,
        dir.path(),
        BTreeMap::new(),
    );
    // New weights every 10 updates, swapped in at once in training episodes.
    let config = RemoteConfig {
        publish_every: 10,
        swap: Swap::Immediate,
        evaluate_every: 2,
        batch_steps: 50,
        ..RemoteConfig::default()
    };
    let settings = TrainerSettings {
        name: "trainer".into(),
        config: config.clone(),
        seed: SEED,
    };
    let mut trainer = RemoteTrainer::new(learning, settings);
    let (worker_link, trainer_link) = in_process(16);
    let stop = AtomicBool::new(false);
    let worker_settings = WorkerSettings {
        name: "w".into(),
        config,
        seed: SEED,
        // About as fast as the trainer learns: the episodes are its policies'.
        max_rate: Some(500.0),
        episodes: None,
        verify_samples: true,
        exploration_correlation: 0.0,
    };
    let mut summaries = Vec::new();
    let (mut bests, mut heard) = (Vec::new(), Vec::new());
    // The learner stays on this thread (libtorch's modules are not Send); the worker drives
    // on another.
    std::thread::scope(|scope| {
        let worker = scope.spawn(|| {
            let driven = worker::run(&mut env, &worker_settings, worker_link, &stop, |event| {
                if let WorkerEvent::Episode(summary) = event {
                    summaries.push(summary.clone());
                }
            });
            stop.store(true, Ordering::Relaxed);
            driven.unwrap()
        });
        let trained = trainer.run(trainer_link, &stop, |event| match event {
            TrainerEvent::Train(TrainEvent::BestPolicy(score)) => bests.push(*score),
            TrainerEvent::Train(TrainEvent::Evaluation(evaluations)) => {
                heard.extend(evaluations.iter().map(|e| e.report.episode))
            }
            TrainerEvent::Rejected { reason, .. } => panic!("rejected: {reason}"),
            _ => {}
        });
        stop.store(true, Ordering::Relaxed);
        trained.unwrap();
        worker.join().unwrap();
    });

    let evaluations: Vec<&EpisodeSummary> = summaries.iter().filter(|s| s.evaluation).collect();
    assert!(
        evaluations.len() >= 3,
        "{} evaluations in {} episodes",
        evaluations.len(),
        summaries.len()
    );
    for (k, summary) in summaries.iter().enumerate() {
        // Every second episode once weights arrived; each sent the weights it drove with.
        let expected = summary.policy_version > 0 && k % 2 == 1;
        assert_eq!(summary.evaluation, expected, "episode {k}");
        assert_eq!(summary.policy.is_some(), expected, "episode {k}");
        if let Some(weights) = &summary.policy {
            assert_eq!(weights.version, summary.policy_version, "episode {k}");
        }
    }
    // Newer weights came while an evaluation drove (so that driving one version throughout
    // is what the replays below test): the episode after a long one started with a newer
    // version.
    let overtaken = (1..summaries.len() - 1).filter(|&k| {
        summaries[k].evaluation
            && summaries[k].length >= 50
            && summaries[k + 1].policy_version > summaries[k].policy_version
    });
    assert!(
        overtaken.count() > 0,
        "no evaluation was overtaken by newer weights"
    );

    // The trainer kept each evaluation that beat the ones before it, in the order they came
    // (the last ones the worker drove may have come after the trainer's budget).
    let driven: Vec<u64> = evaluations.iter().map(|s| s.episode).collect();
    assert!(
        heard.len() >= 3,
        "the trainer heard of evaluations {heard:?}"
    );
    assert_eq!(heard, driven[..heard.len()]);
    let mut best: Option<(Score, &EpisodeSummary)> = None;
    let mut improvements = 0;
    for summary in &evaluations[..heard.len()] {
        let score = score(summary);
        if best.is_none_or(|(b, _)| score.beats(&b)) {
            best = Some((score, summary));
            improvements += 1;
        }
    }
    let (best_score, best_summary) = best.unwrap();
    assert_eq!(bests.len(), improvements, "{bests:?}");
    let kept = trainer.learning().counters().best.unwrap();
    assert_eq!(kept.mean_return, best_score.mean_return);

    // Replayed from the same reset, the policy file drives the best evaluation again.
    let file = PolicyFile::read(&dir.path().join(POLICY_FILE)).unwrap();
    let mut replay = sim();
    let seed = worker_reset_seed(SEED, best_summary.episode);
    let again = evaluate(&mut replay, |o| file.policy.act(o), Some(seed)).unwrap();
    assert_eq!(again.report.length, best_summary.length as usize);
    assert!(
        (again.report.episode_return - best_summary.episode_return).abs() < 1e-9,
        "replayed {} against {}",
        again.report.episode_return,
        best_summary.episode_return
    );
    // And each evaluation episode was one version's deterministic actor throughout.
    for summary in &evaluations {
        let weights = summary.policy.as_ref().unwrap();
        let actor = remote::weights::policy(weights, &space, action_dim).unwrap();
        let mut replay = sim();
        let seed = worker_reset_seed(SEED, summary.episode);
        let again = evaluate(&mut replay, |o| actor.act(o), Some(seed)).unwrap();
        assert!(
            (again.report.episode_return - summary.episode_return).abs() < 1e-9,
            "episode {}: replayed {} against {}",
            summary.episode,
            again.report.episode_return,
            summary.episode_return
        );
    }
}
