//! `ptbc-coordinator` refuses bad input before it creates anything. (Being an integration test
//! of this package also makes `cargo test` build the binary the end-to-end tests start.)

use std::process::Command;

fn coordinator(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_ptbc-coordinator"))
        .args(args)
        .output()
        .expect("run ptbc-coordinator")
}

#[test]
fn malformed_run_id_is_refused() {
    let dir = std::env::temp_dir().join(format!("ptbc-coord-cli-{}", std::process::id()));
    let out = coordinator(&[
        "--run-id",
        "nothex",
        "--agents",
        "10",
        "--out",
        &dir.to_string_lossy(),
    ]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--run-id"));
}

#[test]
fn agent_count_must_match_the_scenario() {
    let dir = std::env::temp_dir().join(format!("ptbc-coord-cli2-{}", std::process::id()));
    let out = coordinator(&[
        "--run-id",
        "0123456789abcdef",
        "--agents",
        "7",
        "--out",
        &dir.to_string_lossy(),
    ]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("--agents 7") && err.contains("network.agents = 10"),
        "{err}"
    );
}

#[test]
fn resolved_stdin_must_hold_a_resolved_scenario() {
    use std::io::Write;
    use std::process::Stdio;
    let dir = std::env::temp_dir().join(format!("ptbc-coord-cli3-{}", std::process::id()));
    let mut child = Command::new(env!("CARGO_BIN_EXE_ptbc-coordinator"))
        .args(["--run-id", "0123456789abcdef", "--agents", "10", "--out"])
        .arg(&dir)
        .arg("--resolved-stdin")
        .stdin(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("run ptbc-coordinator");
    let _ = child
        .stdin
        .take()
        .expect("stdin piped")
        .write_all(b"name = \"not bincode\"\n");
    let out = child.wait_with_output().expect("wait for ptbc-coordinator");
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("--resolved-stdin") && err.contains("resolved by `ptbc run`"),
        "{err}"
    );
    assert!(!dir.exists(), "nothing may be written for bad input");
}

#[test]
fn resolved_stdin_excludes_a_scenario_of_the_command_line() {
    let out = coordinator(&[
        "--run-id",
        "0123456789abcdef",
        "--agents",
        "10",
        "--out",
        "/nonexistent",
        "--resolved-stdin",
        "--scenario",
        "x.toml",
    ]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("cannot be used with"));
}
