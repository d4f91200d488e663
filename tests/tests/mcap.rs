//! MCAP recordings (issue 18): `--mcap` writes DIR/run.mcap in every mode, read back with the
//! Python `mcap` package by `examples/python/read_mcap.py` (channels and schemas as the README
//! documents, /metrics = metrics.csv and /agents/* = trajectory.csv value for value, the
//! attachments equal the files); the result files are the same with and without it; a run
//! killed mid-way leaves a file readable up to its last whole chunk.

use ptbc_tests::net::Net;
use ptbc_tests::*;
use rustix::process::Signal;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

const TIMEOUT: Duration = Duration::from_secs(240);

fn script() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples/python/read_mcap.py")
}

fn paper() -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../scenarios/paper-example-1.toml")
        .to_string_lossy()
        .into_owned()
}

/// read_mcap.py DIR ARGS, which must succeed; its JSON report.
fn read_mcap(dir: &Path, args: &[&str]) -> serde_json::Value {
    let out = run_with_deadline(
        Command::new(python::interpreter())
            .arg(script())
            .arg(dir)
            .args(args)
            .stdin(Stdio::null()),
        TIMEOUT,
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "read_mcap.py {}: {stderr}",
        dir.display()
    );
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("read_mcap.py output: {e}"))
}

fn ptbc_in(mode: &str, out: &Path, extra: &[&str]) {
    let (s, o) = (paper(), out.to_string_lossy().into_owned());
    let mut args = vec![mode, &s, "--out", &o, "--quiet", "--no-plots"];
    args.extend_from_slice(extra);
    ptbc_ok(&args, TIMEOUT);
}

#[test]
fn run_mcap_of_the_paper_example_in_every_mode_equals_the_csv_files() {
    let dir = tempdir("mcap-modes");
    let (sim, run, plain) = (dir.join("simulate"), dir.join("run"), dir.join("plain"));
    ptbc_in("simulate", &sim, &["--mcap"]);
    ptbc_in("run", &run, &["--mcap"]);
    ptbc_in("simulate", &plain, &[]);
    assert!(!plain.join("run.mcap").exists(), "run.mcap without --mcap");

    let r = read_mcap(&run, &["--same-as", &sim.to_string_lossy()]);
    let s = read_mcap(&sim, &[]);
    for report in [&r, &s] {
        let channels: Vec<&str> = report["channels"]
            .as_array()
            .unwrap()
            .iter()
            .map(|c| c.as_str().unwrap())
            .collect();
        let mut want = vec!["/clock", "/links", "/metrics"];
        let agents: Vec<String> = (1..=10).map(|i| format!("/agents/{i}")).collect();
        want.extend(agents.iter().map(String::as_str));
        want.sort();
        assert_eq!(channels, want, "{report}");
        assert_eq!(
            report["metrics_messages"], report["metrics_rows"],
            "{report}"
        );
        assert_eq!(
            report["metrics_rows"].as_u64(),
            Some(metrics(&run).len() as u64)
        );
        // One message per agent per recorded point.
        assert_eq!(
            report["agent_messages"].as_u64(),
            Some(trajectory(&run).1.len() as u64),
            "{report}"
        );
    }
    // The result files do not depend on the recording, in either mode.
    for f in ["metrics.csv", "trajectory.csv"] {
        assert_same_file(&plain, &sim, f);
        assert_same_file(&plain, &run, f);
    }
}

#[test]
fn compare_records_both_protocols() {
    let dir = tempdir("mcap-compare");
    let out = dir.join("out");
    ptbc_in("compare", &out, &["--mcap"]);
    for kind in ["prescribed", "asymptotic"] {
        let r = read_mcap(&out.join(kind), &[]);
        assert_eq!(r["metrics_messages"], r["metrics_rows"], "{kind}: {r}");
    }
}

#[test]
fn a_run_killed_mid_way_leaves_a_recording_readable_up_to_its_last_whole_chunk() {
    let dir = tempdir("mcap-killed");
    // The paper example released at 2 simulated seconds per wall second: ~5 s, killed after 1000 rows.
    let scenario = paper();
    let out = dir.join("out");
    let mut net = Net::going(&scenario, &out, &["--mcap", "--pace", "2"], 10, 1000).owning(dir);
    std::thread::sleep(Duration::from_millis(300));
    net.coordinator().signal(Signal::KILL);
    let end = net.finish();
    end.assert_code(Some(1), "ptbc run must fail");
    let r = read_mcap(&net.out, &["--killed"]);
    assert_eq!(r["summary_section"], false, "{r}");
    let got = r["metrics_messages"].as_u64().unwrap();
    let rows = metrics(&net.out).len() as u64;
    assert!(
        got >= 500 && got <= rows,
        "{got} /metrics messages, {rows} rows: {r}"
    );
    net.assert_nothing_left();
}
