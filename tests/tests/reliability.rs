//! Reliability II (issue 12, parts 1–4 and 7): every failure leaves a complete summary (or, on
//! a full disk, none), results files end at a complete row, a results directory describes one
//! run, the run does not depend on the launcher reading its pipes, start-up waits have limits,
//! and the messages of part 7. Real processes, real signals, a real full disk.
//!
//! Every run is owned by a [`Net`] (see `ptbc_tests::net`), whose `Drop` kills whatever of its
//! run is still there and removes the run's iceoryx2 files.

use ptbc_tests::net::{DEADLINE, Net, children, wait_for};
use ptbc_tests::*;
use rustix::process::Signal;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

// ---------------------------------------------------------------------------------------------
// Scenarios and helpers
// ---------------------------------------------------------------------------------------------

/// The paper's example with a fixed step `dt` after T: more grid points, same network.
fn paper_with_dt(dir: &Path, dt: f64) -> String {
    let text = ptbc_numerics::scenario::PAPER_EXAMPLE
        .replace("t_end = 10.0", &format!("t_end = 10.0\ndt = {dt}"));
    assert!(text.contains("dt = "), "the paper example changed");
    write_text(dir, &format!("paper-dt-{dt}.toml"), &text)
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

/// `ptbc simulate SCENARIO --out DIR/reference --no-plots -q`: what a clean run writes.
fn reference(dir: &Path, scenario: &str) -> PathBuf {
    let sim = dir.join("reference");
    let sim_s = sim.to_string_lossy().into_owned();
    let o = ptbc(
        &["simulate", scenario, "--out", &sim_s, "--no-plots", "-q"],
        DEADLINE,
    );
    assert!(o.status.success(), "{}", text(&o.stderr));
    sim
}

/// Asserts that every CSV file in `dir` ends with a complete row (or is empty).
fn assert_csv_rows_complete(dir: &Path) {
    for name in ["metrics.csv", "trajectory.csv"] {
        let Ok(bytes) = std::fs::read(dir.join(name)) else {
            continue;
        };
        assert!(
            bytes.is_empty() || bytes.ends_with(b"\n"),
            "{name} ends mid-row: …{:?}",
            text(&bytes[bytes.len().saturating_sub(80)..])
        );
    }
}

/// Asserts that `dir/name` is a prefix, row by row, of the clean run's `reference/name`, with
/// `rows` data rows, and that it ends at a complete row.
fn assert_row_prefix(dir: &Path, reference: &Path, name: &str, rows: usize) {
    let got = std::fs::read_to_string(dir.join(name)).expect("result file");
    let want = std::fs::read_to_string(reference.join(name)).expect("reference file");
    assert!(got.ends_with('\n'), "{name} ends mid-row");
    assert!(
        want.starts_with(&got),
        "{name} is not a prefix of the clean run's (first difference at line {})",
        got.lines()
            .zip(want.lines())
            .position(|(a, b)| a != b)
            .map_or(0, |i| i + 1)
    );
    assert_eq!(got.lines().count(), rows + 1, "{name}: rows vs summary");
}

// ---------------------------------------------------------------------------------------------
// Part 1: a coordinator that dies or hangs mid-run
// ---------------------------------------------------------------------------------------------

/// Breaks the coordinator of a going run with `sig` (default options) and checks what is left:
/// `ptbc run` exits 1 within 6 s, summary.json says failed naming the coordinator and
/// `reason_has`, and metrics.csv is a row-complete prefix of the clean run.
fn coordinator_broken_by(sig: Signal, name: &str, reason_has: &[&str]) {
    let dir = tempdir(name);
    let scenario = paper_with_dt(&dir, 0.0002);
    let out = dir.join("out");
    let mut net = Net::going(&scenario, &out, &["--wait", "block", "--no-plots"], 10, 300);
    let coordinator = net.coordinator();
    let broken = Instant::now();
    coordinator.signal(sig);
    let end = net.finish();
    let took = broken.elapsed();
    coordinator.signal(Signal::KILL);
    end.assert_code(Some(1), "ptbc run must fail");
    assert!(
        took < Duration::from_secs(6),
        "ptbc run took {took:?} to end after the coordinator's {sig:?}"
    );
    let s = net.summary();
    assert_eq!(s["status"], "failed", "{s}");
    let reason = s["reason"].as_str().unwrap_or_default();
    for want in reason_has.iter().chain(&["coordinator"]) {
        assert!(reason.contains(want), "reason {reason:?} lacks {want:?}");
    }
    assert!(
        s["notes"].to_string().contains("written by ptbc run"),
        "{s}"
    );
    assert_eq!(
        s["execution"]["coordinator_pid"].as_i64(),
        Some(i64::from(coordinator.pid))
    );
    assert_eq!(
        s["execution"]["agent_pids"].as_array().map(Vec::len),
        Some(10)
    );
    end.assert_stderr_has(&[
        format!("ptbc run: error: {reason}"),
        "summary.json written by ptbc run".to_owned(),
    ]);
    let done = s["grid_points_done"].as_u64().expect("grid_points_done") as usize;
    assert!(done >= 300, "only {done} rows");
    let sim = reference(&dir, &scenario);
    assert_row_prefix(&out, &sim, "metrics.csv", done);
    assert_csv_rows_complete(&out);
    net.assert_nothing_left();
}

#[test]
fn coordinator_sigkill_mid_run_leaves_a_failed_summary_of_the_rows_on_disk() {
    coordinator_broken_by(
        Signal::KILL,
        "rel-kill-coordinator",
        &["the coordinator died", "SIGKILL"],
    );
}

#[test]
fn coordinator_sigstop_mid_run_is_killed_and_leaves_a_failed_summary_naming_the_stall() {
    coordinator_broken_by(
        Signal::STOP,
        "rel-stop-coordinator",
        &[
            "is stopped (SIGSTOP)",
            "said nothing for",
            "so ptbc run killed it",
        ],
    );
}

// ---------------------------------------------------------------------------------------------
// Part 2: a full disk
// ---------------------------------------------------------------------------------------------

/// A small tmpfs mounted for one test, unmounted when dropped.
struct SmallDisk {
    dir: PathBuf,
    /// The mount point's parent, removed after the unmount (fields drop after `drop`).
    _scratch: TempDir,
}

impl SmallDisk {
    /// `None` (with a message) when not root: only root may mount.
    fn mount(name: &str, size: &str) -> Option<Self> {
        if !rustix::process::geteuid().is_root() {
            eprintln!("skipped: mounting a small tmpfs needs root");
            return None;
        }
        let scratch = tempdir(name);
        let dir = scratch.join("disk");
        std::fs::create_dir_all(&dir).expect("mount point");
        let o = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(&dir)
            .output()
            .expect("running mount");
        assert!(o.status.success(), "mount: {}", text(&o.stderr));
        Some(Self {
            dir,
            _scratch: scratch,
        })
    }
}

impl Drop for SmallDisk {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(&self.dir).output();
    }
}

/// The checks of a command that ran into a full disk: exit 1, one line on stderr naming the
/// path and "no space left", summary.json complete (valid JSON) or absent, complete CSV rows.
fn assert_full_disk_failure(o: &Output, out: &Path, prefix: &str) {
    let err = text(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    let lines: Vec<&str> = err.lines().collect();
    assert_eq!(lines.len(), 1, "one error line expected:\n{err}");
    assert!(lines[0].starts_with(prefix), "{err}");
    assert!(err.contains("no space left on device"), "{err}");
    assert!(err.contains(&out.to_string_lossy().into_owned()), "{err}");
    match std::fs::read_to_string(out.join("summary.json")) {
        Ok(t) => {
            let s: serde_json::Value = serde_json::from_str(&t).expect("summary.json complete");
            assert_eq!(s["status"], "failed", "{s}");
            assert!(
                s["reason"]
                    .as_str()
                    .unwrap_or_default()
                    .contains("no space left")
            );
            let rows = metrics(out).len();
            assert_eq!(s["grid_points_done"].as_u64(), Some(rows as u64), "{s}");
        }
        Err(e) => assert_eq!(e.kind(), std::io::ErrorKind::NotFound, "{e}"),
    }
    assert_csv_rows_complete(out);
    let names: Vec<String> = std::fs::read_dir(out)
        .map(|d| {
            d.flatten()
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .collect()
        })
        .unwrap_or_default();
    assert!(
        !names.iter().any(|n| n.ends_with(".tmp")),
        "a temporary file stayed: {names:?}"
    );
}

#[test]
fn a_full_disk_fails_the_run_with_one_line_and_leaves_complete_files() {
    let Some(disk) = SmallDisk::mount("rel-full-disk", "1m") else {
        return;
    };
    let dir = tempdir("rel-full-disk-scenario");
    let scenario = paper_with_dt(&dir, 0.001);
    let out = disk.dir.join("run");
    let mut net = Net::start(&scenario, &out, &["--wait", "block"]);
    let end = net.finish();
    let o = Output {
        status: end.status,
        stdout: Vec::new(),
        stderr: end.stderr.clone().into_bytes(),
    };
    assert_full_disk_failure(&o, &out, "ptbc run: error: writing ");
    if out.join("summary.json").exists() {
        net.adopt_summary();
        net.assert_nothing_left();
    } else {
        let info: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("run.json")).expect("run.json"))
                .expect("run.json is JSON");
        let id = info["run_id"].as_str().expect("run id");
        let left = leftovers(id);
        assert!(left.is_empty(), "run {id} left {left:?}");
    }
    // The same disk, now fuller: simulate fails the same way.
    let sim = disk.dir.join("simulate");
    let o = ptbc(
        &["simulate", &scenario, "--out", &sim.to_string_lossy(), "-q"],
        DEADLINE,
    );
    assert_full_disk_failure(&o, &sim, "error: ");
}

// ---------------------------------------------------------------------------------------------
// Part 3: a results directory describes one run
// ---------------------------------------------------------------------------------------------

fn files_under(dir: &Path) -> Vec<String> {
    let mut found = Vec::new();
    fn walk(root: &Path, dir: &Path, found: &mut Vec<String>) {
        for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
            let p = e.path();
            if p.is_dir() {
                walk(root, &p, found);
            } else {
                found.push(
                    p.strip_prefix(root)
                        .unwrap_or(&p)
                        .to_string_lossy()
                        .into_owned(),
                );
            }
        }
    }
    walk(dir, dir, &mut found);
    found.sort();
    found
}

#[test]
fn a_run_into_a_directory_of_earlier_runs_leaves_none_of_their_files() {
    let dir = tempdir("rel-one-run");
    let out = dir.join("out");
    let out_s = out.to_string_lossy().into_owned();
    // Earlier runs of every kind in the same directory: a compare (its figure, table and two
    // halves), replaced by a simulate with figures, replaced by a run without figures.
    let o = ptbc(&["compare", "--out", &out_s, "-q"], DEADLINE);
    assert!(o.status.success(), "{}", text(&o.stderr));
    let compared = files_under(&out);
    for f in [
        "compare.json",
        "compare.png",
        "prescribed/metrics.csv",
        "asymptotic/plots/yhat.png",
    ] {
        assert!(
            compared.contains(&f.to_owned()),
            "compare wrote no {f}: {compared:?}"
        );
    }
    // Results of another kind are refused without --force (exit 2, nothing touched) ...
    let o = ptbc(&["simulate", "--out", &out_s, "-q"], DEADLINE);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o.stderr));
    assert!(text(&o.stderr).contains("--force"), "{}", text(&o.stderr));
    assert_eq!(
        files_under(&out),
        compared,
        "a refused run touched the directory"
    );
    // ... and replaced with it.
    let o = ptbc(&["simulate", "--out", &out_s, "-q", "--force"], DEADLINE);
    assert!(o.status.success(), "{}", text(&o.stderr));
    let simulated = files_under(&out);
    assert!(
        simulated.contains(&"plots/yhat.png".to_owned()),
        "{simulated:?}"
    );
    let stale: Vec<&String> = simulated
        .iter()
        .filter(|f| {
            f.starts_with("compare") || f.starts_with("prescribed") || f.starts_with("asymptotic")
        })
        .collect();
    assert!(stale.is_empty(), "files of the compare remain: {stale:?}");
    std::fs::write(out.join("my-notes.txt"), b"mine\n").unwrap();

    // The run's own scenario simulated with figures, then run into the same directory without
    // figures (the same scenario, so no --force): no figure of the simulation remains.
    let scenario = paper_with_dt(&dir, 0.01);
    let o = ptbc(
        &["simulate", &scenario, "--out", &out_s, "-q", "--force"],
        DEADLINE,
    );
    assert!(o.status.success(), "{}", text(&o.stderr));
    assert!(files_under(&out).contains(&"plots/yhat.png".to_owned()));
    let mut net = Net::start(&scenario, &out, &["--no-plots"]);
    let end = net.finish();
    end.assert_code(Some(0), "the run must succeed");
    net.adopt_summary();
    let now = files_under(&out);
    let want: Vec<String> = [
        "initial_conditions.json",
        "metrics.csv",
        "my-notes.txt",
        "run.json",
        "scenario.toml",
        "summary.json",
        "trajectory.csv",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    assert_eq!(now, want, "files of an earlier run remain");
    // Every file is this run's.
    let s = net.summary();
    let run: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("run.json")).unwrap()).unwrap();
    assert_eq!(run["run_id"], s["execution"]["run_id"]);
    assert_eq!(s["execution"]["mode"], "run");
    assert!(
        std::fs::read_to_string(out.join("scenario.toml"))
            .unwrap()
            .contains("dt = 0.01")
    );
    net.assert_nothing_left();
}

// ---------------------------------------------------------------------------------------------
// Part 4: the run does not depend on the launcher
// ---------------------------------------------------------------------------------------------

#[test]
fn a_launcher_stopped_for_ten_seconds_mid_run_does_not_hold_the_run() {
    let dir = tempdir("rel-stop-launcher");
    let scenario = paper_with_dt(&dir, 0.001);
    let out = dir.join("out");
    let mut net = Net::going(&scenario, &out, &["--no-plots"], 10, 100);
    net.launcher.signal(Signal::STOP);
    let stopped = Instant::now();
    let rows_at_stop = net.rows();
    // The run goes on without the launcher (to its end, where the coordinator writes the
    // summary, unless the machine is too slow for that in 10 s).
    let mut finished_while_stopped = false;
    while stopped.elapsed() < Duration::from_secs(10) {
        if !finished_while_stopped
            && std::fs::read_to_string(out.join("summary.json"))
                .ok()
                .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
                .is_some_and(|s| s["status"] == "completed")
        {
            finished_while_stopped = true;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    assert_eq!(
        net.launcher.state(),
        Some('T'),
        "the launcher is not stopped"
    );
    let rows_after = net.rows();
    net.launcher.signal(Signal::CONT);
    let end = net.finish();
    // Without the launcher reading its pipe the run must still move on a long way: at least
    // 1000 grid points in 10 s (the whole run when the machine is not loaded).
    assert!(
        finished_while_stopped || rows_after >= rows_at_stop + 1000,
        "the run hardly moved while ptbc run was stopped for 10 s: {rows_at_stop} rows at the \
         stop, {rows_after} after 10 s"
    );
    if !finished_while_stopped {
        eprintln!(
            "note: the run went from {rows_at_stop} to {rows_after} rows in the 10 s, not to its end"
        );
    }
    end.assert_code(Some(0), "the run must complete");
    end.assert_stderr_has(&["ptbc run was stopped for", "and goes on (SIGCONT)"]);
    let sim = reference(&dir, &scenario);
    for f in ["metrics.csv", "trajectory.csv"] {
        assert_same_file(&out, &sim, f);
    }
    net.assert_nothing_left();
}

#[test]
fn a_launcher_stopped_before_it_starts_the_agents_fails_the_run_by_the_startup_limit() {
    let dir = tempdir("rel-stop-launcher-early");
    // Enough agents that the coordinator's set-up takes far longer than the moment the test
    // needs to stop the launcher after it appears.
    let scenario = write_text(&dir, "n120.toml", &random_balanced_scenario(120, 5, 3.2));
    let out = dir.join("out");
    let mut net = Net::start(&scenario, &out, &["--startup-timeout", "2", "--no-plots"]);
    let launcher = net.launcher;
    wait_for("the coordinator is started", DEADLINE, || {
        children(launcher.pid)
            .iter()
            .any(|(_, a)| a.first().is_some_and(|p| p.ends_with("ptbc-coordinator")))
    });
    launcher.signal(Signal::STOP);
    let agents = children(launcher.pid)
        .iter()
        .filter(|(_, a)| a.first().is_some_and(|p| p.ends_with("ptbc-agent")))
        .count();
    // The coordinator gives up on its own, the launcher still stopped: it writes the failed
    // summary itself once it has the scenario; stopped before it even handed the scenario
    // over, the coordinator cannot, exits, and `ptbc run` writes the summary after SIGCONT.
    let summary = out.join("summary.json");
    let start = Instant::now();
    wait_for("the coordinator gives up", DEADLINE, || {
        summary.exists()
            || !children(launcher.pid)
                .iter()
                .any(|(_, a)| a.first().is_some_and(|p| p.ends_with("ptbc-coordinator")))
    });
    let gave_up_after = start.elapsed();
    let had_scenario = summary.exists();
    launcher.signal(Signal::CONT);
    let end = net.finish();
    if agents > 0 {
        eprintln!("skipped: the launcher had started {agents} agents before it was stopped");
        return;
    }
    assert!(
        gave_up_after < Duration::from_secs(30),
        "gave up only after {gave_up_after:?}"
    );
    let s = summary_of(&out);
    let reason = s["reason"].as_str().unwrap_or_default().to_owned();
    assert_eq!(s["status"], "failed", "{s}");
    let limit = if had_scenario {
        "did not connect and report ready within 2 s"
    } else {
        "the scenario did not arrive on stdin within 2 s"
    };
    for want in [
        limit,
        &format!("ptbc run (pid {})", launcher.pid),
        "is stopped (SIGSTOP)",
    ] {
        assert!(reason.contains(want), "reason {reason:?} lacks {want:?}");
    }
    end.assert_code(Some(1), "the run must fail");
    end.assert_stderr_has(&[format!("ptbc run: error: {reason}")]);
    net.adopt_summary();
    net.assert_nothing_left();
}

fn summary_of(dir: &Path) -> serde_json::Value {
    // The file appears by a rename, so it is complete once it is there.
    summary(dir)
}

// ---------------------------------------------------------------------------------------------
// Part 7: messages
// ---------------------------------------------------------------------------------------------

#[test]
fn a_prescribed_time_the_clock_cannot_resolve_is_refused_with_the_limit() {
    let dir = tempdir("rel-tiny-t");
    let text_ = ptbc_numerics::scenario::PAPER_EXAMPLE.replace("T = 3.0", "T = 1e-300");
    assert!(text_.contains("T = 1e-300"));
    let scenario = write_text(&dir, "tiny.toml", &text_);
    let out = dir.join("out");
    let out_s = out.to_string_lossy().into_owned();
    let want = format!(
        "error: scenario {scenario}: protocol.T: 1e-300 is below what the clock can resolve: T \
         must be at least 7.22e-282 (with solver.tau_max = 25 the last step before T ends \
         ε = T·e^(−τ_max) before it, and below ε = 1.01e-292 steps and gains lose double \
         precision)"
    );
    for args in [
        vec!["check", &scenario],
        vec!["simulate", &scenario, "--out", &out_s],
        vec!["run", &scenario, "--out", &out_s],
    ] {
        let o = ptbc(&args, DEADLINE);
        let err = text(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        assert_eq!(err.lines().next(), Some(want.as_str()), "{args:?}");
        assert!(!out.exists(), "{args:?} wrote {}", out.display());
    }
    // At the limit it runs.
    let ok = write_text(
        &dir,
        "small.toml",
        &ptbc_numerics::scenario::PAPER_EXAMPLE.replace("T = 3.0", "T = 7.22e-282"),
    );
    let o = ptbc(&["check", &ok], DEADLINE);
    assert!(o.status.success(), "{}", text(&o.stderr));
}

#[test]
fn a_failure_of_every_agent_is_one_line_with_quiet() {
    let dir = tempdir("rel-one-line");
    let text_ = ptbc_numerics::scenario::PAPER_EXAMPLE.replace("\"0.5*sin(x2)\"", "\"x1^1e6\"");
    assert!(text_.contains("x1^1e6"));
    let scenario = write_text(&dir, "pow.toml", &text_);
    let out = dir.join("run");
    let mut net = Net::start(&scenario, &out, &[]);
    let end = net.finish();
    end.assert_code(Some(1), "ptbc run must fail");
    let lines: Vec<&str> = end.stderr.lines().collect();
    assert_eq!(lines.len(), 1, "{}", end.stderr);
    assert!(
        lines[0].starts_with("ptbc run: error: agent ")
            && lines[0].contains(" computed a non-finite x[1] (NaN) at step 0 (t = 0)"),
        "{}",
        end.stderr
    );
    net.adopt_summary();
    net.assert_nothing_left();

    let sim = dir.join("simulate");
    let o = ptbc(
        &["simulate", &scenario, "--out", &sim.to_string_lossy(), "-q"],
        DEADLINE,
    );
    assert_eq!(o.status.code(), Some(1));
    let err = text(&o.stderr);
    assert_eq!(err.lines().count(), 1, "{err}");
    assert!(
        err.starts_with("error: agent 1: x[1] became NaN at step 0"),
        "{err}"
    );
}

#[test]
fn a_command_line_error_is_one_line_and_the_usage() {
    for (args, first, usage) in [
        (
            vec!["run", "--bogus"],
            "error: unexpected argument '--bogus' found (tip: to pass '--bogus' as a value, use '-- --bogus')",
            "Usage: ptbc run [OPTIONS] [SCENARIO] (more: ptbc run --help)",
        ),
        (
            vec!["simulate", "--wait"],
            "error: unexpected argument '--wait' found (tip: to pass '--wait' as a value, use '-- --wait')",
            "Usage: ptbc simulate [OPTIONS] [SCENARIO] (more: ptbc simulate --help)",
        ),
        (
            vec!["run", "--wait", "fast"],
            "error: invalid value 'fast' for '--wait <WAIT>' (possible values: block, spin-block, yield)",
            "Usage: ptbc run [OPTIONS] [SCENARIO] (more: ptbc run --help)",
        ),
        (
            vec!["frobnicate"],
            "error: unrecognized subcommand 'frobnicate'",
            "Usage: ptbc [OPTIONS] <COMMAND> (more: ptbc --help)",
        ),
    ] {
        let o = ptbc(&args, DEADLINE);
        let err = text(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        assert_eq!(err, format!("{first}\n{usage}\n"), "{args:?}");
    }
}

#[test]
fn checking_a_large_network_logs_its_validation_phase() {
    let dir = tempdir("rel-check-large");
    let scenario = write_text(&dir, "n1000.toml", &random_balanced_scenario(1000, 3, 3.2));
    let o = ptbc(&["check", &scenario], DEADLINE);
    let err = text(&o.stderr);
    assert!(o.status.success(), "{err}");
    for want in [
        "validating 1000 agents (spectra of dense 1000×1000 matrices) …",
        "validating 1000 agents (spectra of dense 1000×1000 matrices): done in ",
    ] {
        assert!(err.contains(want), "stderr lacks {want:?}:\n{err}");
    }
    // Quiet: nothing.
    let o = ptbc(&["check", &scenario, "-q"], DEADLINE);
    assert!(o.status.success());
    assert_eq!(text(&o.stderr), "");
}
