//! Faults (issue 4, parts 1–8 and 11): every way a run can break ends cleanly, says why, keeps
//! what it gathered and leaves nothing behind. Real processes, real signals. The faults of
//! issue 12 (a coordinator that cannot write its summary, a full disk, a stopped launcher) are
//! in `reliability.rs`.
//!
//! Every test owns its processes through [`Net`] (see `ptbc_tests::net`), whose `Drop` kills
//! whatever of its run is still there and removes the run's iceoryx2 files, so a failing test
//! does not leak into the next one.

use ptbc_runtime::ipc::RunId;
use ptbc_tests::net::{DEADLINE, Net, wait_gone};
use ptbc_tests::*;
use rustix::process::Signal;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

// ---------------------------------------------------------------------------------------------
// Scenarios
// ---------------------------------------------------------------------------------------------

/// The paper's example with a fixed step `dt` after T (more grid points, same network).
fn paper_with_dt(dir: &Path, name: &str, dt: f64) -> String {
    let text = ptbc_numerics::scenario::PAPER_EXAMPLE
        .replace("t_end = 10.0", &format!("t_end = 10.0\ndt = {dt}"));
    assert!(
        text.contains("dt = "),
        "the paper example changed its [solver] section"
    );
    write_text(dir, name, &text)
}

/// About 42 000 grid points: far longer than any test lets it run before breaking it.
fn long_scenario(dir: &Path) -> String {
    paper_with_dt(dir, "long.toml", 0.0002)
}

/// About 14 000 grid points: a few seconds, long enough to do things to it while it runs.
fn medium_scenario(dir: &Path) -> String {
    paper_with_dt(dir, "medium.toml", 0.001)
}

fn now_unix() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .expect("clock after 1970")
        .as_secs_f64()
}

/// Runs `ptbc ARGS` to its end (with a deadline).
fn ptbc_out(args: &[&str]) -> Output {
    ptbc(args, DEADLINE)
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

fn metrics_rows(dir: &Path) -> usize {
    metrics(dir).len()
}

/// Asserts that `o` exited with 2 (bad input) and that its stderr says every one of `wants`;
/// returns the stderr.
fn assert_refused(o: &Output, wants: &[impl AsRef<str>]) -> String {
    let err = text(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    for want in wants {
        let want = want.as_ref();
        assert!(err.contains(want), "stderr lacks {want:?}: {err}");
    }
    err
}

/// `ptbc run --wait block EXTRA` of the long scenario in a fresh directory `name`, going: all
/// ten agents seen and 300 metrics rows written.
fn long_run(name: &str, extra: &[&str]) -> Net {
    let dir = tempdir(name);
    let scenario = long_scenario(&dir);
    let mut args = vec!["--wait", "block"];
    args.extend_from_slice(extra);
    Net::going(&scenario, &dir.join("out"), &args, 10, 300).owning(dir)
}

/// `ptbc simulate SCENARIO --out DIR/simulate --quiet`: the directory and how it ended.
fn simulate_in(dir: &Path, scenario: &str) -> (PathBuf, Output) {
    let sim = dir.join("simulate");
    let sim_s = sim.to_string_lossy().into_owned();
    let o = ptbc_out(&["simulate", scenario, "--out", &sim_s, "--quiet"]);
    (sim, o)
}

/// [`simulate_in`], which must succeed: the reference a run is compared with.
fn reference(dir: &Path, scenario: &str) -> PathBuf {
    let (sim, o) = simulate_in(dir, scenario);
    assert!(o.status.success(), "{}", text(&o.stderr));
    sim
}

/// Seconds from `since` (Unix time) to when the coordinator stopped the run, by its summary.
fn stopped_after(s: &serde_json::Value, since: f64) -> f64 {
    let detected = s["execution"]["stopped_at_unix_s"]
        .as_f64()
        .expect("stopped_at_unix_s");
    detected - since
}

/// Common checks of a run that was stopped early: the summary has the status, the reason,
/// and exactly the rows that are on disk.
fn assert_stopped_with(net: &Net, status: &str, reason_has: &[&str]) -> serde_json::Value {
    let s = net.summary();
    assert_eq!(s["status"], status, "{s}");
    let reason = s["reason"].as_str().unwrap_or_default();
    for want in reason_has {
        assert!(reason.contains(want), "reason {reason:?} lacks {want:?}");
    }
    let done = s["grid_points_done"].as_u64().expect("grid_points_done") as usize;
    assert!(done > 0, "nothing gathered before the stop: {s}");
    assert!(
        done < s["grid_points"].as_u64().unwrap_or(0) as usize,
        "the run was not stopped mid-way: {s}"
    );
    assert_eq!(
        metrics_rows(&net.out),
        done,
        "metrics.csv must hold every grid point gathered"
    );
    s
}

// ---------------------------------------------------------------------------------------------
// 1. SIGKILL of an agent
// ---------------------------------------------------------------------------------------------

#[test]
fn agent_killed_mid_run_fails_the_run_within_a_second_and_keeps_the_results() {
    let mut net = long_run("fault-kill-agent", &[]);
    let victim = net.agent(3);
    let killed_at = now_unix();
    victim.signal(Signal::KILL);
    let end = net.finish();

    end.assert_code(Some(1), "ptbc run must fail");
    let s = assert_stopped_with(
        &net,
        "failed",
        &["agent 3", &format!("pid {}", victim.pid), "died", "t = "],
    );
    let reason = s["reason"].as_str().unwrap_or_default();
    end.assert_stderr_has(&[format!("ptbc run: error: {reason}")]);
    let latency = stopped_after(&s, killed_at);
    assert!(
        (-0.05..1.0).contains(&latency),
        "the coordinator noticed the dead agent {latency:.3} s after the kill (must be < 1 s)"
    );
    net.assert_nothing_left();
}

// ---------------------------------------------------------------------------------------------
// 2. SIGSTOP of an agent
// ---------------------------------------------------------------------------------------------

#[test]
fn agent_stopped_mid_run_trips_the_progress_deadline() {
    let mut net = long_run("fault-stop-agent", &["--progress-timeout", "2"]);
    let victim = net.agent(5);
    let stopped_at = now_unix();
    victim.signal(Signal::STOP);
    let end = net.finish();
    // Nothing may stay stopped behind us, whatever the outcome.
    victim.signal(Signal::CONT);
    victim.signal(Signal::KILL);

    end.assert_code(Some(1), "ptbc run must fail");
    let s = assert_stopped_with(
        &net,
        "failed",
        &[
            "no progress",
            &format!("agent 5 (pid {}) is stopped", victim.pid),
            "t = ",
        ],
    );
    end.assert_stderr_has(&["ptbc run: error: no progress"]);
    let after = stopped_after(&s, stopped_at);
    assert!(
        (1.9..30.0).contains(&after),
        "the 2 s progress deadline fired {after:.3} s after SIGSTOP"
    );
    net.assert_nothing_left();
}

// ---------------------------------------------------------------------------------------------
// 3. SIGKILL of the coordinator
// ---------------------------------------------------------------------------------------------

#[test]
fn coordinator_killed_mid_run_every_agent_exits_on_its_own_within_two_seconds() {
    let mut net = long_run("fault-kill-coordinator", &[]);
    let killed = Instant::now();
    net.coordinator().signal(Signal::KILL);
    wait_gone("every agent exits", net.agents());
    let all_gone = killed.elapsed();
    // The launcher would kill them only after 3 s; before that they went by themselves.
    assert!(
        all_gone < Duration::from_secs(2),
        "agents took {all_gone:?} to exit after the coordinator was killed (must be < 2 s)"
    );
    let end = net.finish();
    end.assert_code(Some(1), "ptbc run must fail");
    end.assert_stderr_has(&[
        "ptbc run: error: the coordinator died",
        "SIGKILL",
        "all 10 agents stopped on their own",
    ]);
    let agents_say: Vec<String> = (1..=10)
        .map(|k| format!("ptbc-agent {k}: error: the coordinator is gone"))
        .collect();
    end.assert_stderr_has(&agents_say);
    // What the coordinator gathered up to its death is on disk (flushed as it goes).
    assert!(
        metrics_rows(&net.out) >= 300,
        "rows lost: {}",
        metrics_rows(&net.out)
    );
    // The coordinator could not write a summary; ptbc run wrote it from those rows (issue 12).
    let s = net.summary();
    assert_eq!(s["status"], "failed", "{s}");
    assert_eq!(
        s["grid_points_done"].as_u64(),
        Some(metrics_rows(&net.out) as u64)
    );
    net.assert_nothing_left();
}

#[test]
fn coordinator_stopped_mid_run_is_killed_by_ptbc_run_after_the_progress_deadline() {
    let mut net = long_run("fault-stop-coordinator", &["--progress-timeout", "2"]);
    let coordinator = net.coordinator();
    coordinator.signal(Signal::STOP);
    let end = net.finish();
    coordinator.signal(Signal::KILL);
    end.assert_code(Some(1), "ptbc run must fail");
    end.assert_stderr_has(&[
        format!(
            "ptbc run: error: the coordinator (pid {}) is stopped (SIGSTOP)",
            coordinator.pid
        ),
        "so ptbc run killed it".to_owned(),
        "all 10 agents stopped on their own".to_owned(),
    ]);
    assert!(metrics_rows(&net.out) >= 300);
    net.assert_nothing_left();
}

// ---------------------------------------------------------------------------------------------
// 4. SIGINT / SIGTERM to `ptbc run`
// ---------------------------------------------------------------------------------------------

fn interrupt_with(sig: Signal, name: &str) {
    let mut net = long_run(&format!("fault-{name}"), &[]);
    net.launcher.signal(sig);
    let end = net.finish();
    let sig = sig.as_raw();
    end.assert_code(
        Some(128 + sig),
        &format!("ptbc run must exit with 128 + {sig} after stopping in order"),
    );
    assert_stopped_with(&net, "interrupted", &[&format!("signal {sig}")]);
    end.assert_stderr_has(&["ptbc run: interrupted by signal"]);
    net.assert_nothing_left();
}

#[test]
fn sigint_to_ptbc_run_stops_everything_and_flushes_with_exit_130() {
    interrupt_with(Signal::INT, "sigint");
}

#[test]
fn sigterm_to_ptbc_run_stops_everything_and_flushes_with_exit_143() {
    interrupt_with(Signal::TERM, "sigterm");
}

#[test]
fn sigkill_of_ptbc_run_alone_still_stops_the_run_in_order_and_leaves_nothing() {
    let mut net = long_run("fault-kill-launcher", &[]);
    net.launcher.signal(Signal::KILL);
    let end = net.finish();
    assert_eq!(end.status.code(), None, "the launcher was killed");
    // Its children got SIGTERM through their parent-death signal: the coordinator stopped the
    // agents, wrote what it had and, finding itself alone, removed the run's files.
    wait_gone("the orphaned run stops", &net.children());
    assert_stopped_with(&net, "interrupted", &["signal 15"]);
    net.assert_nothing_left();
}

// ---------------------------------------------------------------------------------------------
// 5. Agents started by hand
// ---------------------------------------------------------------------------------------------

/// `ptbc-agent ARGS`, to its end.
fn agent_by_hand(args: &[&str]) -> Output {
    run_with_deadline(Command::new(bin("ptbc-agent")).args(args), DEADLINE)
}

#[test]
fn agent_with_a_wrong_run_id_gives_up_within_its_connect_timeout_and_leaves_nothing() {
    let run = RunId::random().to_string();
    let start = Instant::now();
    let out = agent_by_hand(&[
        "--run-id",
        &run,
        "--agent",
        "1",
        "--agents",
        "10",
        "--connect-timeout",
        "1",
    ]);
    let took = start.elapsed();
    let err = assert_refused(
        &out,
        &[
            format!("no coordinator of run {run} answered within 1"),
            "check --run-id".to_owned(),
        ],
    );
    assert!(!err.contains("panicked"), "{err}");
    assert!(
        took < Duration::from_secs(30),
        "gave up only after {took:?}"
    );
    let left = leftovers(&run);
    assert!(left.is_empty(), "the lost agent left {left:?}");
}

#[test]
fn agents_started_by_hand_are_rejected_and_the_run_goes_on_unharmed() {
    let dir = tempdir("fault-hand-agents");
    let scenario = medium_scenario(&dir);
    let out = dir.join("run");
    let mut net = Net::going(&scenario, &out, &["--wait", "block"], 10, 100);
    let run = net.run_id().to_owned();
    let taken = net.agent(3).pid;
    // (arguments, exit code, what the message must say)
    let cases: Vec<(Vec<String>, i32, Vec<String>)> = vec![
        (
            vec!["--agent".into(), "3".into(), "--agents".into(), "10".into()],
            2,
            vec![
                "rejected by the coordinator".into(),
                format!("agent 3 of run {run} is already taken by pid {taken}"),
            ],
        ),
        (
            vec![
                "--agent".into(),
                "11".into(),
                "--agents".into(),
                "10".into(),
            ],
            2,
            vec!["--agent 11 is beyond --agents 10".into()],
        ),
        (
            vec![
                "--agent".into(),
                "11".into(),
                "--agents".into(),
                "11".into(),
            ],
            2,
            vec![format!("cannot join run {run}"), "check --agents".into()],
        ),
        (
            vec!["--agent".into(), "3".into(), "--agents".into(), "5".into()],
            2,
            vec![
                format!("cannot join run {run}"),
                "this run has 10 agents, not 5".into(),
            ],
        ),
        (
            vec![
                "--agent".into(),
                "12".into(),
                "--agents".into(),
                "12".into(),
            ],
            2,
            vec!["check --agents".into()],
        ),
    ];
    let handles: Vec<_> = cases
        .into_iter()
        .map(|(args, code, wants)| {
            let run = run.clone();
            std::thread::spawn(move || {
                let mut all = vec![
                    "--run-id".to_owned(),
                    run,
                    "--connect-timeout".to_owned(),
                    "20".to_owned(),
                ];
                all.extend(args.iter().cloned());
                let refs: Vec<&str> = all.iter().map(String::as_str).collect();
                (args, code, wants, agent_by_hand(&refs))
            })
        })
        .collect();
    for h in handles {
        let (args, code, wants, out) = h.join().expect("hand agent thread");
        let err = text(&out.stderr);
        assert_eq!(out.status.code(), Some(code), "ptbc-agent {args:?}: {err}");
        for w in &wants {
            assert!(
                err.contains(w.as_str()),
                "ptbc-agent {args:?}: {err:?} lacks {w:?}"
            );
        }
        assert!(!err.contains("panicked"), "{err}");
    }
    assert!(
        net.is_running(),
        "the run ended before all hand-started agents were turned away; the test needs a longer scenario"
    );
    let end = net.finish();
    end.assert_code(Some(0), "the run must go on unharmed");
    let s = net.summary();
    assert_eq!(s["status"], "completed", "{s}");
    let sim = reference(&dir, &scenario);
    for f in ["metrics.csv", "trajectory.csv", "initial_conditions.json"] {
        assert_same_file(&out, &sim, f);
    }
    net.assert_nothing_left();
}

// ---------------------------------------------------------------------------------------------
// 6. Non-finite values
// ---------------------------------------------------------------------------------------------

/// f₁ = x₁² escapes to infinity within a fraction of a second from the paper's initial values.
fn blow_up_scenario(dir: &Path) -> String {
    let text = ptbc_numerics::scenario::PAPER_EXAMPLE.replace(
        r#"f = ["0.5*sin(x2)", "0.2*cos(x3)", "2*sin(2*x1)"]"#,
        r#"f = ["x1*x1", "0.2*cos(x3)", "2*sin(2*x1)"]"#,
    );
    assert!(text.contains("x1*x1"), "the paper example changed its f");
    write_text(dir, "blow-up.toml", &text)
}

#[test]
fn non_finite_value_stops_run_and_simulate_naming_agent_step_t_and_quantity() {
    let dir = tempdir("fault-non-finite");
    let scenario = blow_up_scenario(&dir);

    let (sim, o) = simulate_in(&dir, &scenario);
    let err = text(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    let sim_summary = summary(&sim);
    assert_eq!(sim_summary["status"], "failed");
    let reason = sim_summary["reason"].as_str().unwrap_or_default();
    for want in ["agent ", "x[1] became", " at step ", "(t = "] {
        assert!(
            reason.contains(want),
            "simulate reason {reason:?} lacks {want:?}"
        );
        assert!(err.contains(want), "simulate stderr lacks {want:?}: {err}");
    }
    // The same note every time: the coarse pass, stopped when the run fails, is not asked
    // where it got to (it raced: "interrupted" or its own blow-up, whichever came first).
    let notes = sim_summary["notes"].to_string();
    assert!(
        notes.contains("no error estimate: the run did not complete"),
        "{notes}"
    );
    assert!(!notes.contains("coarse pass"), "{notes}");
    let sim_rows = metrics(&sim);
    assert!(sim_rows.len() > 10, "rows before the blow-up must be kept");
    assert_eq!(
        sim_rows.len(),
        sim_summary["grid_points_done"].as_u64().unwrap_or(0) as usize
    );

    let mut net = Net::start(&scenario, &dir.join("run"), &["--wait", "block"]);
    // Over in a moment: the processes are taken from the summary, not watched.
    let end = net.finish();
    net.adopt_summary();
    end.assert_code(Some(1), "ptbc run must fail");
    let s = assert_stopped_with(
        &net,
        "failed",
        &["agent ", "computed a non-finite x[1]", " at step ", "(t = "],
    );
    let reason = s["reason"].as_str().unwrap_or_default();
    end.assert_stderr_has(&[format!("ptbc run: error: {reason}")]);
    // The same step as the reference: both stop where the state left the finite numbers.
    let sim_step = sim_summary["reason"]
        .as_str()
        .and_then(|r| r.split(" at step ").nth(1))
        .and_then(|r| r.split_whitespace().next())
        .unwrap_or("?")
        .to_owned();
    assert!(
        reason.contains(&format!(" at step {sim_step} ")),
        "run {reason:?} vs simulate step {sim_step}"
    );
    // Everything before it is kept, and it is exactly what the reference keeps.
    for f in ["metrics.csv", "trajectory.csv"] {
        assert_same_file(&net.out, &sim, f);
    }
    net.assert_nothing_left();
}

// ---------------------------------------------------------------------------------------------
// 7. Stale resources and `ptbc clean`
// ---------------------------------------------------------------------------------------------

#[test]
fn after_kill_dash_nine_of_a_whole_run_the_next_run_works_and_clean_removes_only_the_dead() {
    let dir = tempdir("fault-stale");
    let long = long_scenario(&dir);
    let mut dead = Net::going(&long, &dir.join("dead"), &["--wait", "block"], 10, 200);
    let dead_id = dead.run_id().to_owned();
    // kill -9 of every process of the run at once: nobody gets to clean up.
    let mut all = dead.children();
    all.push(dead.launcher);
    for p in &all {
        p.signal(Signal::KILL);
    }
    let killed = Instant::now();
    let _ = dead.finish();
    wait_gone("the killed run's processes are gone", &all);
    assert!(
        !leftovers(&dead_id).is_empty(),
        "kill -9 left nothing behind, so this test shows nothing"
    );

    // The next run starts and succeeds next to the stale files.
    let medium = medium_scenario(&dir);
    let out = dir.join("next");
    let mut next = Net::going(&medium, &out, &["--wait", "block"], 10, 100);
    let next_id = next.run_id().to_owned();
    // Older than the grace period, so `clean --grace 1` may take the dead run's files.
    while killed.elapsed() < Duration::from_millis(1500) {
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(
        next.is_running(),
        "the next run ended before `ptbc clean` ran"
    );
    let live_before = leftovers(&next_id).len();
    let o = ptbc_out(&["clean", "--grace", "1"]);
    let stdout = text(&o.stdout);
    assert!(o.status.success(), "ptbc clean: {}", text(&o.stderr));
    assert!(
        stdout.contains(&format!("run {dead_id}: removed")),
        "ptbc clean did not report the dead run:\n{stdout}"
    );
    assert!(
        !stdout.contains(&format!("run {next_id}: removed")),
        "ptbc clean touched the live run:\n{stdout}"
    );
    let left = leftovers(&dead_id);
    assert!(left.is_empty(), "ptbc clean left {left:?}");
    assert!(
        next.is_running(),
        "the live run died while `ptbc clean` ran"
    );
    let live_after = leftovers(&next_id).len();
    assert!(
        live_before > 0 && live_after >= live_before,
        "the live run's files went from {live_before} to {live_after}"
    );

    let end = next.finish();
    end.assert_code(Some(0), "the next run must succeed");
    assert_eq!(next.summary()["status"], "completed");
    let sim = reference(&dir, &medium);
    assert_same_file(&out, &sim, "metrics.csv");
    next.assert_nothing_left();
    dead.assert_nothing_left();
}

// ---------------------------------------------------------------------------------------------
// 8. Resource limits
// ---------------------------------------------------------------------------------------------

/// `sh -c 'ULIMIT; exec ptbc ARGS'`.
fn ptbc_under_ulimit(ulimit: &str, args: &[&str]) -> Output {
    let mut cmd = Command::new("sh");
    cmd.arg("-c")
        .arg(format!("{ulimit} && exec \"$0\" \"$@\""))
        .arg(bin("ptbc"))
        .args(args);
    run_with_deadline(&mut cmd, DEADLINE)
}

#[test]
fn too_few_file_descriptors_are_refused_before_anything_is_spawned() {
    let dir = tempdir("fault-ulimit");
    let out = dir.join("out");
    let out_s = out.to_string_lossy().into_owned();
    let o = ptbc_under_ulimit("ulimit -n 64", &["run", "--out", &out_s]);
    let err = assert_refused(
        &o,
        &[
            "10 agents do not fit this machine's limits",
            "RLIMIT_NOFILE",
            "ulimit -n",
            "hard limit",
        ],
    );
    assert!(!err.contains("panicked"), "{err}");
    assert!(
        !err.contains("starting the network"),
        "a process was started: {err}"
    );
    assert!(!out.exists(), "nothing may be written: {}", out.display());
}

#[test]
fn a_low_soft_fd_limit_is_raised_and_the_run_works() {
    let dir = tempdir("fault-soft-ulimit");
    let scenario = write_text(&dir, "n3.toml", &random_balanced_scenario(3, 11, 3.2));
    let out = dir.join("out");
    let out_s = out.to_string_lossy().into_owned();
    let o = ptbc_under_ulimit(
        "ulimit -Sn 64",
        &["run", &scenario, "--out", &out_s, "--quiet"],
    );
    assert!(o.status.success(), "{}", text(&o.stderr));
    let s = summary(&out);
    assert_eq!(s["status"], "completed");
    assert_nothing_left(&s);
}

#[test]
fn a_million_agents_are_refused_at_once_by_every_command() {
    let dir = tempdir("fault-million");
    // A ring of 10⁶ agents would not fit the 16 MB scenario size limit, so the file gives the
    // count and a few edges: the count is checked before anything else.
    let text_ = ptbc_numerics::scenario::PAPER_EXAMPLE
        .replace("agents = 10", "agents = 1000000")
        .replace("groups = [[1, 2, 3, 4], [5, 6, 7, 8, 9, 10]]", "");
    assert!(text_.contains("agents = 1000000"));
    let scenario = write_text(&dir, "million.toml", &text_);
    let out = dir.join("out");
    let out_s = out.to_string_lossy().into_owned();

    let start = Instant::now();
    let o = ptbc_out(&["run", &scenario, "--out", &out_s]);
    let took = start.elapsed();
    assert_refused(
        &o,
        &[
            "1000000 agents do not fit this machine's limits",
            "at most 4096 agents",
            "RLIMIT_NOFILE",
            "ulimit",
        ],
    );
    assert!(!out.exists(), "nothing may be written");
    assert!(took < Duration::from_secs(20), "refusing took {took:?}");

    for cmd in ["simulate", "check"] {
        let start = Instant::now();
        let o = ptbc_out(&[cmd, &scenario, "--out", &out_s][..if cmd == "check" { 2 } else { 4 }]);
        let err = text(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "ptbc {cmd}: {err}");
        assert!(
            err.contains("network.agents") && err.contains("beyond what ptbc supports (2000)"),
            "ptbc {cmd}: {err}"
        );
        assert!(start.elapsed() < Duration::from_secs(20));
        assert!(!out.exists());
    }
}
