//! End-to-end tests of the `la3d` binary.

use std::process::Command;

fn la3d() -> Command {
    Command::new(env!("CARGO_BIN_EXE_la3d"))
}

#[test]
fn help_lists_the_subcommands() {
    let out = la3d().arg("--help").output().unwrap();
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).unwrap();
    for sub in ["bench", "pnp-trials"] {
        assert!(text.contains(sub), "--help does not list {sub}:\n{text}");
    }
}

/// Runs `la3d pnp-trials` for 5 small-far trials with seed 3 and returns the parsed output.
fn small_far_trials(path: &std::path::Path) -> serde_json::Value {
    let out = la3d()
        .args([
            "pnp-trials",
            "--regime",
            "small-far",
            "--trials",
            "5",
            "--seed",
            "3",
            "--out",
        ])
        .arg(path)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn pnp_trials_writes_trials_and_answers() {
    let dir = std::env::temp_dir().join(format!("la3d-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let data = small_far_trials(&dir.join("trials.json"));
    let trials = data["trials"].as_array().unwrap();
    assert_eq!(trials.len(), 5);
    assert_eq!(data["regime"], "small-far");
    assert_eq!(data["iterations"], 1000);
    for t in trials {
        assert_eq!(t["points_in_obj"].as_array().unwrap().len(), 500);
        assert!(t["la3d"]["t"].is_array(), "la3d found no pose: {t}");
    }
    // Same seed, same trials.
    let other = small_far_trials(&dir.join("again.json"));
    assert_eq!(data["trials"][4]["pixels"], other["trials"][4]["pixels"]);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn an_unwritable_output_is_a_clear_error() {
    let out = la3d()
        .args([
            "pnp-trials",
            "--regime",
            "opencv",
            "--trials",
            "1",
            "--out",
            "/nonexistent-dir/x.json",
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("/nonexistent-dir/x.json"), "{err}");
}
