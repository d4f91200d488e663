//! The `ptbc` command line itself: help, the embedded example, exit codes.

use std::process::Command;

fn ptbc(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_ptbc"))
        .args(args)
        .output()
        .expect("run ptbc")
}

#[test]
fn every_subcommand_has_help_with_examples() {
    for sub in ["run", "simulate", "check", "example"] {
        let out = ptbc(&[sub, "--help"]);
        assert!(out.status.success(), "{sub} --help");
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(
            text.contains("Example"),
            "{sub} --help has no examples:\n{text}"
        );
    }
}

#[test]
fn example_prints_the_embedded_default_scenario() {
    let out = ptbc(&["example"]);
    assert!(out.status.success());
    assert_eq!(
        String::from_utf8_lossy(&out.stdout),
        ptbc_numerics::scenario::PAPER_EXAMPLE
    );
}

#[test]
fn unknown_subcommand_and_flag_exit_2() {
    assert_eq!(ptbc(&["frobnicate"]).status.code(), Some(2));
    assert_eq!(ptbc(&["simulate", "--bogus"]).status.code(), Some(2));
}
