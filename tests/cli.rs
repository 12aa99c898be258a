//! The `rtrl` binary as a user runs it: real process, real files.

use std::process::{Command, Output};

fn rtrl(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_rtrl"))
        .args(args)
        .env_remove("RTRL_CONFIG")
        .output()
        .expect("run the rtrl binary")
}

fn text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

#[test]
fn doctor_proves_libtorch_learns() {
    let out = rtrl(&["doctor", "--json", "--device", "cpu", "--seed", "3"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON object");
    let initial = report["initial_loss"].as_f64().unwrap();
    let final_loss = report["final_loss"].as_f64().unwrap();
    assert_eq!(report["device"], "Cpu");
    assert!(final_loss * 10.0 < initial, "{report}");
}

#[test]
fn train_says_plainly_what_it_runs() {
    let out = rtrl(&["train", "--device", "cpu"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let stdout = text(&out.stdout);
    assert!(stdout.contains("not implemented yet"), "{stdout}");
    assert!(stdout.contains("libtorch OK on Cpu"), "{stdout}");
}

#[test]
fn config_file_and_flags_combine() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("rtrl.toml");
    std::fs::write(&path, "seed = 9\ndevice = \"cuda:1\"\n").unwrap();
    let out = rtrl(&[
        "--config",
        path.to_str().unwrap(),
        "--device",
        "cpu",
        "config",
    ]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    assert_eq!(text(&out.stdout), "seed = 9\ndevice = \"cpu\"\n");
}

#[test]
fn bad_config_key_fails_with_file_key_and_line() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("typo.toml");
    std::fs::write(&path, "seed = 1\ndevise = \"cpu\"\n").unwrap();
    let out = rtrl(&["--config", path.to_str().unwrap(), "config"]);
    assert!(!out.status.success());
    let stderr = text(&out.stderr);
    assert!(stderr.contains("typo.toml"), "{stderr}");
    assert!(stderr.contains("unknown field `devise`"), "{stderr}");
    assert!(stderr.contains("line 2"), "{stderr}");
}

#[test]
fn missing_config_file_is_named() {
    let out = rtrl(&["--config", "/nonexistent/rtrl.toml", "config"]);
    assert!(!out.status.success());
    assert!(text(&out.stderr).contains("cannot read config file /nonexistent/rtrl.toml"));
}
