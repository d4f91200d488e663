//! `ptbc-agent` started by hand with bad arguments is refused with a clear message and exit 2.
//! (Being an integration test of this package also makes `cargo test` build the binary that the
//! end-to-end tests in tests/ start.)

use std::process::Command;

fn agent(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_ptbc-agent"))
        .args(args)
        .output()
        .expect("run ptbc-agent")
}

#[test]
fn malformed_run_id_is_refused() {
    let out = agent(&["--run-id", "xyz", "--agent", "1", "--agents", "10"]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--run-id") && err.contains("xyz"), "{err}");
}

#[test]
fn agent_zero_is_refused() {
    let out = agent(&[
        "--run-id",
        "0123456789abcdef",
        "--agent",
        "0",
        "--agents",
        "10",
    ]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("numbered from 1"));
}

#[test]
fn missing_arguments_exit_2() {
    assert_eq!(agent(&[]).status.code(), Some(2));
    assert_eq!(agent(&["--bogus"]).status.code(), Some(2));
}
