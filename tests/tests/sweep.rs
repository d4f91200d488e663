//! `ptbc sweep` end to end: its rows equal separate `ptbc simulate` runs of each combination bit
//! for bit (two swept keys; a Monte Carlo over seeds), bad keys, values and combinations are
//! refused before any run, `--resume` skips finished rows, and SIGINT keeps them.

use ptbc_numerics::scenario::PAPER_EXAMPLE;
use ptbc_tests::{bin, ptbc, ptbc_ok, spawn_piped, summary, tempdir};
use std::path::Path;
use std::time::{Duration, Instant};

const TIMEOUT: Duration = Duration::from_secs(300);

/// The summary.json fields of sweep.csv's metric columns (same names); the last column,
/// estimated_relative_error, is `error_estimate.overall_relative`.
const METRICS: [&str; 8] = [
    "e_y0",
    "e_yhat_t_minus",
    "e_y_t_minus",
    "first_below_1e3",
    "first_below_1e6",
    "e_yhat_max_after_t",
    "e_y_max_after_t",
    "control_max",
];

/// sweep.csv as (header, rows of fields); no field of these sweeps needs quoting.
fn read_csv(dir: &Path) -> (Vec<String>, Vec<Vec<String>>) {
    let text = std::fs::read_to_string(dir.join("sweep.csv")).expect("sweep.csv");
    let mut lines = text.lines();
    let split = |l: &str| l.split(',').map(String::from).collect::<Vec<_>>();
    let header = split(lines.next().expect("header"));
    let rows = lines.map(split).collect();
    (header, rows)
}

fn col(header: &[String], name: &str) -> usize {
    header
        .iter()
        .position(|h| h == name)
        .unwrap_or_else(|| panic!("no column {name} in {header:?}"))
}

/// The paper example with `key = value` lines replaced (keys unique in the file).
fn variant(replace: &[(&str, &str)]) -> String {
    let mut text = String::new();
    for line in PAPER_EXAMPLE.lines() {
        let key = line.split('=').next().unwrap_or("").trim();
        match replace.iter().find(|(k, _)| *k == key) {
            Some((k, v)) => text.push_str(&format!("{k} = {v}\n")),
            None => {
                text.push_str(line);
                text.push('\n');
            }
        }
    }
    for (k, _) in replace {
        assert!(
            PAPER_EXAMPLE
                .lines()
                .any(|l| l.split('=').next().unwrap_or("").trim() == *k),
            "{k} is not a line of the example"
        );
    }
    text
}

/// Every metric of `row` equals the summary.json of a simulate of `replace`, bit for bit.
fn assert_row_equals_simulate(
    header: &[String],
    row: &[String],
    replace: &[(&str, &str)],
    dir: &Path,
) {
    let file = dir.join("scenario.toml");
    std::fs::write(&file, variant(replace)).unwrap();
    let out = dir.join("sim");
    ptbc_ok(
        &[
            "-q",
            "simulate",
            file.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--no-plots",
            "--force",
        ],
        TIMEOUT,
    );
    let s = summary(&out);
    assert_eq!(row[col(header, "status")], "completed");
    assert_eq!(
        row[col(header, "steps")],
        s["steps"].to_string(),
        "{replace:?}"
    );
    assert_eq!(row[col(header, "seed")], s_seed(&out), "{replace:?}");
    let estimate = (
        "estimated_relative_error",
        &s["error_estimate"]["overall_relative"],
    );
    for (m, theirs) in METRICS.map(|m| (m, &s[m])).into_iter().chain([estimate]) {
        let ours = &row[col(header, m)];
        match theirs.as_f64() {
            Some(v) => assert_eq!(
                ours.parse::<f64>().map(f64::to_bits),
                Ok(v.to_bits()),
                "{m} of {replace:?}: sweep {ours}, simulate {v}"
            ),
            None => assert_eq!(ours, "", "{m} of {replace:?}"),
        }
    }
}

fn s_seed(dir: &Path) -> String {
    let ic: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("initial_conditions.json")).unwrap(),
    )
    .unwrap();
    ic["seed"].to_string()
}

#[test]
fn two_keys_every_row_equals_simulate_of_its_combination() {
    let dir = tempdir("sweep-two-keys");
    let out = dir.join("sweep");
    ptbc_ok(
        &[
            "-q",
            "sweep",
            "--set",
            "protocol.T=2,3",
            "--set",
            "protocol.k1=3,3.4,4",
            "--jobs",
            "2",
            "--out",
            out.to_str().unwrap(),
        ],
        TIMEOUT,
    );
    let (header, rows) = read_csv(&out);
    assert_eq!(rows.len(), 6);
    let mut i = 0;
    for t in ["2", "3"] {
        for k1 in ["3", "3.4", "4"] {
            let row = &rows[i];
            assert_eq!(row[col(&header, "row")], i.to_string());
            assert_eq!(row[col(&header, "protocol.T")], t);
            assert_eq!(row[col(&header, "protocol.k1")], k1);
            assert_row_equals_simulate(&header, row, &[("T", t), ("k1", k1)], &dir);
            i += 1;
        }
    }
    let json = summary_json(&out);
    assert_eq!(json["completed"], 6);
    assert_eq!(json["status"], "completed");
    assert!(json["aggregates"]["e_yhat_t_minus"]["median"].is_number());
    assert!(out.join("plots/sweep_heatmap.png").is_file());
    assert!(out.join("plots/sweep_heatmap.svg").is_file());
    assert!(
        !out.join("runs").exists(),
        "no per-run files without --keep-runs"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

fn summary_json(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("sweep.json")).unwrap()).unwrap()
}

#[test]
fn seeds_equal_simulate_runs_with_initial_seed_set() {
    let dir = tempdir("sweep-seeds");
    let out = dir.join("sweep");
    ptbc_ok(
        &[
            "-q",
            "sweep",
            "--seeds",
            "1..20",
            "--out",
            out.to_str().unwrap(),
        ],
        TIMEOUT,
    );
    let (header, rows) = read_csv(&out);
    assert_eq!(rows.len(), 20);
    for (i, row) in rows.iter().enumerate() {
        let seed = (i + 1).to_string();
        assert_eq!(row[col(&header, "seed")], seed);
        assert_row_equals_simulate(&header, row, &[("seed", &seed)], &dir);
    }
    assert!(out.join("plots/sweep_seeds.png").is_file());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bad_keys_values_and_combinations_exit_2_before_any_run() {
    let dir = tempdir("sweep-bad");
    let cases: [(&[&str], &[&str]); 6] = [
        (&["--set", "protocol.foo=1,2"], &["protocol.foo", "1"]),
        (&["--set", "protocol.T=1,abc"], &["protocol.T=abc"]),
        (&["--set", "initial.seed=1.5"], &["initial.seed=1.5"]),
        (
            &["--set", "protocol.T=1,2", "--set", "protocol.h=3,1.5"],
            &["protocol.h=1.5"],
        ),
        (
            &["--set", "network.edges[99].weight=1"],
            &["network.edges[99].weight"],
        ),
        (&["--seeds", "5..2"], &["--seeds 5..2"]),
    ];
    for (i, (args, expect)) in cases.iter().enumerate() {
        let out = dir.join(format!("case{i}"));
        let mut all = vec!["sweep", "--out", out.to_str().unwrap()];
        all.extend_from_slice(args);
        let o = ptbc(&all, TIMEOUT);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{all:?}: {err}");
        let line = err
            .lines()
            .find(|l| l.starts_with("error:"))
            .unwrap_or_else(|| panic!("{all:?}: no error line in {err}"));
        for e in *expect {
            assert!(line.contains(e), "{all:?}: {line:?} does not name {e:?}");
        }
        assert!(!out.join("sweep.csv").exists(), "{all:?} started running");
        assert!(!err.contains("panicked"), "{err}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn resume_skips_finished_rows() {
    let dir = tempdir("sweep-resume");
    let out = dir.join("sweep");
    let o = out.to_str().unwrap();
    let args = [
        "-q",
        "sweep",
        "--set",
        "protocol.T=1,2,3",
        "--no-plots",
        "--out",
        o,
    ];
    ptbc_ok(&args, TIMEOUT);
    let (header, rows) = read_csv(&out);
    assert_eq!(rows.len(), 3);
    // As if the last run had been interrupted: its row is not in the file.
    let text = std::fs::read_to_string(out.join("sweep.csv")).unwrap();
    let kept: Vec<&str> = text.lines().take(3).collect();
    std::fs::write(out.join("sweep.csv"), kept.join("\n") + "\n").unwrap();
    // Without --resume the directory is refused.
    let refused = ptbc(&args, TIMEOUT);
    assert_eq!(refused.status.code(), Some(2));
    let mut resume = args.to_vec();
    resume.push("--resume");
    ptbc_ok(&resume, TIMEOUT);
    let (_, again) = read_csv(&out);
    assert_eq!(again.len(), 3);
    let wall = col(&header, "wall_time_s");
    // The rows kept are the very same lines (their wall time too): they did not run again.
    assert_eq!(again[..2], rows[..2]);
    assert_eq!(
        again[2][..wall],
        rows[2][..wall],
        "the rerun row has the same numbers"
    );
    // Another sweep in the same directory is not a resume.
    let other = [
        "-q",
        "sweep",
        "--set",
        "protocol.T=1,2",
        "--resume",
        "--out",
        o,
    ];
    assert_eq!(ptbc(&other, TIMEOUT).status.code(), Some(2));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn sigint_keeps_the_finished_rows_whole() {
    let dir = tempdir("sweep-sigint");
    let out = dir.join("sweep");
    let mut child = spawn_piped(
        std::process::Command::new(bin("ptbc"))
            .args([
                "sweep",
                "--seeds",
                "1..400",
                "--jobs",
                "2",
                "--no-plots",
                "--out",
            ])
            .arg(&out),
    );
    let start = Instant::now();
    loop {
        let rows = std::fs::read_to_string(out.join("sweep.csv"))
            .map_or(0, |t| t.lines().count().saturating_sub(1));
        if rows >= 3 {
            break;
        }
        assert!(start.elapsed() < TIMEOUT, "no rows written");
        std::thread::sleep(Duration::from_millis(20));
    }
    let pid = rustix::process::Pid::from_raw(child.id() as i32).expect("pid");
    rustix::process::kill_process(pid, rustix::process::Signal::INT).expect("SIGINT");
    let deadline = Instant::now() + Duration::from_secs(30);
    let status = loop {
        if let Some(s) = child.try_wait().expect("wait") {
            break s;
        }
        assert!(
            Instant::now() < deadline,
            "the sweep did not stop at SIGINT"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    assert_eq!(status.code(), Some(130));
    let (header, rows) = read_csv(&out);
    assert!(rows.len() >= 3 && rows.len() < 400, "{} rows", rows.len());
    for (i, r) in rows.iter().enumerate() {
        assert_eq!(r.len(), header.len(), "row {i} is whole");
        assert_eq!(r[col(&header, "status")], "completed");
    }
    // In combination order, a prefix (one job may have finished past a dropped row).
    let idx: Vec<usize> = rows.iter().map(|r| r[0].parse().unwrap()).collect();
    assert!(idx.windows(2).all(|w| w[0] < w[1]), "{idx:?}");
    let json = summary_json(&out);
    assert_eq!(json["status"], "interrupted");
    assert_eq!(json["finished"], rows.len());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn compare_vary_overlays_the_variants_with_a_table() {
    // protocol.T stands in for links.sample_period (issue 13), which another branch adds.
    let dir = tempdir("compare-vary");
    let out = dir.join("vary");
    let o = ptbc_ok(
        &[
            "compare",
            "--vary",
            "protocol.T=2,3",
            "--out",
            out.to_str().unwrap(),
        ],
        TIMEOUT,
    );
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        stdout.contains("protocol.T") && stdout.contains("max E after T"),
        "{stdout}"
    );
    assert_eq!(
        std::fs::read_to_string(out.join("variants.txt")).unwrap(),
        stdout,
        "the table printed is the one written"
    );
    let (header, rows) = read_csv(&out);
    assert_eq!(rows.len(), 2);
    assert_row_equals_simulate(&header, &rows[1], &[("T", "3")], &dir);
    for f in ["plots/sweep.png", "plots/sweep.svg", "sweep_series.csv"] {
        assert!(out.join(f).is_file(), "{f}");
    }
    let bad = ptbc(&["compare", "--vary", "protocol.nope=1"], TIMEOUT);
    assert_eq!(bad.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("--vary protocol.nope=1"));
    let _ = std::fs::remove_dir_all(&dir);
}
