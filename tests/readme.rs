//! The README as a new user reads it: every command it shows works as typed, every page it
//! links exists, and it stays short.

mod common;

use std::path::Path;
use std::process::Command;

use common::{rtrl, shipped_oval_policy, text};

const README: &str = include_str!("../README.md");

/// The command lines of the README's `sh` blocks, comments cut off.
fn shell_lines() -> Vec<String> {
    let mut lines = Vec::new();
    let mut in_sh = false;
    for line in README.lines() {
        if line.starts_with("```") {
            in_sh = line == "```sh";
            continue;
        }
        if in_sh {
            let command = line.split(" #").next().unwrap_or("").trim();
            if !command.is_empty() {
                lines.push(command.to_owned());
            }
        }
    }
    lines
}

// The README's commands are the default build's: the libtorch-free build takes `train`'s
// arguments only to refuse it with the reason (tests/cli.rs).
#[cfg(feature = "torch")]
#[test]
fn every_rtrl_command_in_the_readme_parses_as_typed() {
    let lines = shell_lines();
    let commands: Vec<Vec<&str>> = lines
        .iter()
        .filter_map(|line| line.strip_prefix("rtrl "))
        .map(|args| args.split_whitespace().collect())
        .collect();
    assert!(commands.len() >= 10, "{lines:?}");
    for args in commands {
        // clap checks every flag and value before it prints the help: an unknown flag, a
        // missing value or a wrong subcommand fails here.
        let mut with_help = args.clone();
        if with_help.last() != Some(&"--help") {
            with_help.push("--help");
        }
        let out = rtrl(&with_help);
        assert!(
            out.status.success(),
            "rtrl {}: {}",
            args.join(" "),
            text(&out.stderr)
        );
    }
}

#[test]
fn every_x_command_in_the_readme_is_one_x_knows() {
    let help = Command::new("./x")
        .arg("help")
        .output()
        .expect("run ./x help");
    assert!(help.status.success());
    let help = text(&help.stdout);
    let lines = shell_lines();
    let x_lines: Vec<&String> = lines.iter().filter(|l| l.starts_with("./x ")).collect();
    assert!(x_lines.len() >= 3, "{x_lines:?}");
    for line in x_lines {
        let command = line
            .split_whitespace()
            .take(2)
            .collect::<Vec<_>>()
            .join(" ");
        assert!(
            help.lines().any(|h| h.starts_with(&format!("{command} "))),
            "`{line}`: ./x help does not list {command}:\n{help}"
        );
    }
}

#[test]
fn the_policy_the_readme_suggests_drives_its_track() {
    let policy = shipped_oval_policy();
    assert!(
        README.contains("policies/oval-keys.safetensors"),
        "the README names the policy it tests"
    );
    let out = rtrl(&[
        "run",
        "--policy",
        policy.to_str().unwrap(),
        "--episodes",
        "1",
        "--json",
    ]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let stdout = text(&out.stdout);
    let lap: serde_json::Value = serde_json::from_str(stdout.lines().next().unwrap()).unwrap();
    assert_eq!(lap["finished"], true, "{stdout}");
}

#[test]
fn every_link_of_the_readme_leads_to_a_file_and_it_reads_in_five_minutes() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut links = 0;
    for (i, _) in README.match_indices("](") {
        let target = &README[i + 2..];
        let target = &target[..target.find(')').unwrap()];
        if target.starts_with("http") {
            continue;
        }
        let path = target.split('#').next().unwrap();
        assert!(
            root.join(path).exists(),
            "the README links {target}, which is missing"
        );
        links += 1;
    }
    assert!(links >= 10, "{links} links");
    let lines = README.lines().count();
    assert!(lines < 300, "the README has {lines} lines");
}
