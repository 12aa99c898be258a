//! `rtrl train`, `rtrl run` and `rtrl plot` end to end on a small budget: the run folder and its
//! reports, a resumed run, a policy driven on its own, and clear errors for bad files.

#![cfg(feature = "torch")] // they train: the libtorch-free build has tests/play_build.rs

mod common;

use std::path::Path;

use common::{rtrl, rtrl_on_cpu, tensorboard_scalars, text};

fn lines(path: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|line| serde_json::from_str(line).unwrap())
        .collect()
}

const SMALL_RUN: &str = "seed = 3
[learner]
hidden = [64, 64]
batch_size = 64
[train]
steps = 1500
start_steps = 500
eval_every = 1000
eval_episodes = 2
checkpoint_every = 1000
final_eval_episodes = 2
report_every = 100
";

#[test]
fn train_writes_a_run_that_resumes_runs_and_plots() {
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("small.toml");
    std::fs::write(&config, SMALL_RUN).unwrap();
    let run = dir.path().join("run");
    let (config, run_arg) = (config.to_str().unwrap(), run.to_str().unwrap());
    let out = rtrl(&[
        "--config", config, "--device", "cpu", "train", "--out", run_arg,
    ]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let stdout = text(&out.stdout);
    assert!(stdout.contains("rtrl train: SAC on classic"), "{stdout}");
    assert!(stdout.contains("final evaluation:"), "{stdout}");
    assert!(stdout.contains("rtrl run --policy"), "{stdout}");

    let episodes = lines(&run.join("episodes.jsonl"));
    let trained = episodes.iter().filter(|e| e["evaluation"] == false).count();
    let evaluated = episodes.iter().filter(|e| e["evaluation"] == true).count();
    assert!(trained >= 3, "{trained} training episodes");
    assert_eq!(
        evaluated,
        2 + 2,
        "an evaluation of two episodes at 1000 steps, the final two"
    );
    assert!(stdout.contains("new best policy at step"), "{stdout}");
    assert!(run.join("checkpoint/policy.safetensors").exists());
    let last_step = episodes
        .iter()
        .map(|e| e["env_steps"].as_u64().unwrap())
        .max()
        .unwrap();
    assert!(last_step >= 1500, "{last_step}");
    let updates = lines(&run.join("updates.jsonl"));
    assert!(updates.len() >= 9, "a report every 100 updates");
    assert!(
        updates
            .iter()
            .all(|u| u["critic_loss"].as_f64().unwrap().is_finite())
    );
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["laps"], 2);
    assert!((summary["limit_lap_time"].as_f64().unwrap() - 45.66).abs() < 0.01);

    // A second `train` into the same folder is refused; --resume continues it.
    let again = rtrl(&["--config", config, "train", "--out", run_arg]);
    assert!(!again.status.success());
    assert!(
        text(&again.stderr).contains("--resume"),
        "{}",
        text(&again.stderr)
    );
    let resumed = rtrl(&[
        "--device", "cpu", "train", "--resume", run_arg, "--steps", "2500",
    ]);
    assert!(resumed.status.success(), "{}", text(&resumed.stderr));
    let after = lines(&run.join("episodes.jsonl"));
    assert!(after.len() > episodes.len());
    assert!(
        after
            .iter()
            .any(|e| e["env_steps"].as_u64().unwrap() >= 2500)
    );

    // TensorBoard reads both sessions' event files: every training episode's return, each
    // update report's losses, the evaluations, at their env steps.
    let scalars = tensorboard_scalars(
        &run,
        &[
            "loss/actor",
            "policy/alpha",
            "policy/entropy",
            "speed/updates_per_second",
            "speed/env_steps_per_second",
            "eval/return",
            "eval/finished_fraction",
            "train/finished_laps",
        ],
    );
    let trained_after = after.iter().filter(|e| e["evaluation"] == false).count();
    let returns = scalars["train/return"].as_array().unwrap();
    assert_eq!(returns.len(), trained_after, "{scalars}");
    let first = &after[0];
    assert_eq!(returns[0][0], first["env_steps"]);
    let first_return = first["episode_return"].as_f64().unwrap();
    assert!(
        (returns[0][1].as_f64().unwrap() - first_return).abs() < 1e-3 * first_return.abs().max(1.0)
    );
    let critic_losses = scalars["loss/critic"].as_array().unwrap();
    assert_eq!(critic_losses.len(), lines(&run.join("updates.jsonl")).len());

    // The policy drives on its own, with the observation settings it was trained with.
    let driven = rtrl(&[
        "--device",
        "cpu",
        "run",
        "--policy",
        run_arg,
        "--episodes",
        "2",
        "--json",
    ]);
    assert!(driven.status.success(), "{}", text(&driven.stderr));
    let printed: Vec<serde_json::Value> = text(&driven.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(printed.len(), 3, "two laps and the summary");
    assert_eq!(printed[2]["laps"], 2);
    assert!(printed[0]["length"].as_u64().unwrap() > 0);

    let plotted = rtrl(&["plot", run_arg]);
    assert!(plotted.status.success(), "{}", text(&plotted.stderr));
    let png = image::open(run.join("learning.png")).unwrap();
    assert_eq!((png.width(), png.height()), (1200, 800));

    // Damaged and foreign files get a clear error.
    let policy = run.join("policy.safetensors");
    let bytes = std::fs::read(&policy).unwrap();
    std::fs::write(&policy, &bytes[..bytes.len() / 3]).unwrap();
    let broken = rtrl(&["run", "--policy", policy.to_str().unwrap()]);
    assert!(!broken.status.success());
    assert!(
        text(&broken.stderr).contains("truncated or corrupt"),
        "{}",
        text(&broken.stderr)
    );
    let foreign = rtrl(&["run", "--policy", run.join("config.toml").to_str().unwrap()]);
    assert!(!foreign.status.success());
    assert!(text(&foreign.stderr).contains("config.toml is not a readable rtrl tensor file"));
}

#[test]
fn a_recorded_autopilot_lap_prefills_the_memory_of_a_new_run() {
    let dir = tempfile::tempdir().unwrap();
    let lap = dir.path().join("lap");
    let out = rtrl(&["record", "--sim", "--frames", lap.to_str().unwrap()]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let stdout = text(&out.stdout);
    let steps: usize = stdout
        .split("the autopilot's ")
        .nth(1)
        .and_then(|rest| rest.split(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("{stdout}"));
    assert!(stdout.contains("finished"), "{stdout}");

    let config = dir.path().join("demo.toml");
    let settings = format!(
        "{SMALL_RUN}demonstrations = [{:?}]\n",
        lap.to_str().unwrap()
    )
    .replace("steps = 1500", "steps = 300")
    .replace("start_steps = 500", "start_steps = 100");
    std::fs::write(&config, settings).unwrap();
    let run = dir.path().join("run");
    let out = rtrl_on_cpu(&config, &["train", "--out", run.to_str().unwrap()]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let stdout = text(&out.stdout);
    assert!(
        stdout.contains(&format!("pre-filled the memory with {steps} steps")),
        "{stdout}"
    );
    // The memory in the final checkpoint holds the lap and every env step after it.
    let memory = learn::TensorFile::read(&run.join("checkpoint/memory.safetensors")).unwrap();
    let held = memory.tensors["fill"].int64_value(&[0]) as usize;
    let env_steps = lines(&run.join("episodes.jsonl"))
        .iter()
        .filter(|e| e["evaluation"] == false)
        .map(|e| e["length"].as_u64().unwrap() as usize)
        .sum::<usize>();
    assert_eq!(held, steps + env_steps);

    let pendulum = dir.path().join("pendulum.toml");
    std::fs::write(
        &pendulum,
        format!(
            "[train]\nenv = \"pendulum\"\ndemonstrations = [{:?}]\n",
            lap.to_str().unwrap()
        ),
    )
    .unwrap();
    let out = rtrl(&[
        "--config",
        pendulum.to_str().unwrap(),
        "train",
        "--steps",
        "10",
    ]);
    assert!(!out.status.success());
    assert!(
        text(&out.stderr).contains("demonstrations"),
        "{}",
        text(&out.stderr)
    );

    // A demonstration that is not there is named, and leaves no run behind to block a retry.
    let missing = dir.path().join("missing.toml");
    let absent = dir.path().join("no-such-lap");
    std::fs::write(
        &missing,
        format!(
            "[train]\ndemonstrations = [{:?}]\n",
            absent.to_str().unwrap()
        ),
    )
    .unwrap();
    let blocked = dir.path().join("blocked");
    let out = rtrl(&[
        "--config",
        missing.to_str().unwrap(),
        "train",
        "--out",
        blocked.to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    assert!(
        text(&out.stderr).contains("no-such-lap"),
        "{}",
        text(&out.stderr)
    );
    assert!(!blocked.join("config.toml").exists());
}
