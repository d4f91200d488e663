//! The network as real processes: `ptbc run` (a coordinator and one OS process per agent over
//! iceoryx2) must write exactly the files `ptbc simulate` writes, converge at T, and leave
//! nothing behind.

use ptbc_tests::*;
use std::path::{Path, PathBuf};
use std::time::Duration;

const TIMEOUT: Duration = Duration::from_secs(240);

/// Also the scratch directory's guard: the paths live as long as it does.
fn run_and_simulate(name: &str, extra: &[&str]) -> (PathBuf, PathBuf, serde_json::Value, TempDir) {
    let dir = tempdir(name);
    let net = dir.join("run");
    let sim = dir.join("simulate");
    let net_s = net.to_string_lossy().to_string();
    let sim_s = sim.to_string_lossy().to_string();
    let mut a = vec!["run", "--out", &net_s, "--quiet"];
    a.extend_from_slice(extra);
    let out = ptbc(&a, TIMEOUT);
    assert!(
        out.status.success(),
        "ptbc run {extra:?} failed: {}\n{}",
        String::from_utf8_lossy(&out.stderr),
        String::from_utf8_lossy(&out.stdout)
    );
    let mut b = vec!["simulate", "--out", &sim_s, "--quiet"];
    b.extend_from_slice(extra);
    let out = ptbc(&b, TIMEOUT);
    assert!(
        out.status.success(),
        "ptbc simulate failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    for f in [
        "metrics.csv",
        "trajectory.csv",
        "initial_conditions.json",
        "scenario.toml",
    ] {
        assert_same_file(&net, &sim, f);
    }
    let s = summary(&net);
    assert_eq!(s["status"], "completed", "{s}");
    assert_eq!(s["execution"]["mode"], "run");
    // The error estimate's coarse pass runs in the coordinator as in simulate: the same numbers.
    assert!(s["error_estimate"].is_object(), "{s}");
    assert_eq!(s["error_estimate"], summary(&sim)["error_estimate"]);
    assert_nothing_left(&s);
    (net, sim, s, dir)
}

fn e_yhat_t_minus(s: &serde_json::Value) -> f64 {
    s["e_yhat_t_minus"].as_f64().unwrap()
}

#[test]
fn paper_example_over_ten_processes_equals_simulate() {
    let (_, _, s, _dir) = run_and_simulate("paper", &[]);
    distinct_pids(&s, 10);
    assert!(
        e_yhat_t_minus(&s) <= 1e-9,
        "E_yhat(T-) = {}",
        e_yhat_t_minus(&s)
    );
}

#[test]
fn asymptotic_baseline_equals_simulate() {
    let dir = tempdir("asym-scenario");
    let text = ptbc_numerics::scenario::PAPER_EXAMPLE
        .replace(r#"kind = "prescribed""#, r#"kind = "asymptotic""#);
    let path = write_text(&dir, "asym.toml", &text);
    let (_, _, s, _dir) = run_and_simulate("asym", &[&path]);
    assert_eq!(s["protocol"], "asymptotic");
    // Far from consensus at T without the time-varying gain (docs/model.md §9).
    assert!(e_yhat_t_minus(&s) > 1e-3, "{}", e_yhat_t_minus(&s));
}

/// Issue 15 part 4: repeated prescribed-time windows to t = 10 (ends at 3, 6, 9), each
/// reaching consensus at its end, and the network writes what simulate writes, bit for bit.
#[test]
fn repeated_windows_equal_simulate_and_reach_consensus_at_every_window_end() {
    let dir = tempdir("repeat-scenario");
    let text = ptbc_numerics::scenario::PAPER_EXAMPLE
        .replace("alpha = 2.97", "alpha = 2.97\nafter_T = \"repeat\"");
    assert!(
        text.contains("after_T"),
        "the example's protocol section changed"
    );
    let path = write_text(&dir, "repeat.toml", &text);
    let (net, _, s, _dir) = run_and_simulate("repeat", &[&path]);
    let e_y0 = s["e_y0"].as_f64().unwrap();
    let windows = s["windows"].as_array().unwrap();
    let ends: Vec<f64> = windows.iter().map(|w| w["t_k"].as_f64().unwrap()).collect();
    assert_eq!(ends, [3.0, 6.0, 9.0], "{s}");
    for w in windows {
        let e = w["e_yhat"].as_f64().unwrap();
        assert!(e <= 1e-6 * e_y0, "window {w}: E_yhat(t_k-) = {e}");
        assert_eq!(w["e_yhat_below_1e6"], true, "{w}");
    }
    // Every window's T− and start are recorded, as T− and T are.
    let traj = std::fs::read_to_string(net.join("trajectory.csv")).unwrap();
    for w in windows {
        let t_minus = w["t_minus"].as_f64().unwrap();
        assert!(
            traj.lines()
                .any(|l| l.split(',').next().and_then(|t| t.parse().ok()) == Some(t_minus)),
            "T− of {w} not in trajectory.csv"
        );
    }
}

#[test]
fn without_disturbance_equals_simulate() {
    let (net, _, s, _dir) = run_and_simulate("sigma0", &["--no-disturbance"]);
    assert!(e_yhat_t_minus(&s) <= 1e-9);
    assert!(
        metrics(&net).iter().all(|r| r[4] == 0.0),
        "σ = 0 must leave no disturbance error"
    );
}

#[test]
fn disturbance_injected_at_agent_3_is_estimated_before_t() {
    let (net, _, s, _dir) = run_and_simulate(
        "disturb3",
        &["--no-disturbance", "--disturb", "3@1.0=4,-3,2,1"],
    );
    assert!(
        e_yhat_t_minus(&s) <= 1e-9,
        "E_yhat(T-) = {}",
        e_yhat_t_minus(&s)
    );
    let (header, rows) = trajectory(&net);
    let col = |name: &str| header.iter().position(|h| h == name).unwrap();
    let (t, agent) = (col("t"), col("agent"));
    let w: Vec<usize> = (1..=3).map(|k| col(&format!("w_{k}"))).collect();
    let what: Vec<usize> = (1..=3).map(|k| col(&format!("what_{k}"))).collect();
    let err = |r: &Vec<f64>| {
        w.iter()
            .zip(&what)
            .map(|(&a, &b)| (r[a] - r[b]).powi(2))
            .sum::<f64>()
            .sqrt()
    };
    let agent3: Vec<&Vec<f64>> = rows.iter().filter(|r| r[agent] == 3.0).collect();
    let at_onset = agent3
        .iter()
        .find(|r| r[t] == 1.0)
        .expect("row at the onset");
    assert!(
        err(at_onset) > 1.0,
        "the injected disturbance must show at its onset"
    );
    for r in agent3.iter().filter(|r| r[t] < 1.0) {
        assert_eq!(
            err(r),
            0.0,
            "no disturbance before the onset (t = {})",
            r[t]
        );
    }
    let before_t: Vec<f64> = agent3
        .iter()
        .filter(|r| r[t] >= 2.5 && r[t] < 3.0)
        .map(|r| err(r))
        .collect();
    assert!(!before_t.is_empty());
    assert!(
        before_t.iter().all(|&e| e < 1e-6),
        "agent 3's estimate error before T: {before_t:?}"
    );
    for r in rows.iter().filter(|r| r[agent] != 3.0) {
        assert_eq!(err(r), 0.0, "only agent 3 is disturbed");
    }
}

#[test]
fn fifty_agents_on_a_random_balanced_signed_graph() {
    let dir = tempdir("n50-scenario");
    let path = write_text(&dir, "n50.toml", &random_balanced_scenario(50, 7, 3.2));
    let (_, _, s, _dir) = run_and_simulate("n50", &[&path]);
    distinct_pids(&s, 50);
    assert!(
        e_yhat_t_minus(&s) <= 1e-9,
        "E_yhat(T-) = {}",
        e_yhat_t_minus(&s)
    );
}

#[test]
fn two_runs_at_once_do_not_see_each_other() {
    let dir = tempdir("concurrent");
    let other = write_text(&dir, "n12.toml", &random_balanced_scenario(12, 3, 3.5));
    let handles: Vec<_> = [vec![], vec![other.clone()]]
        .into_iter()
        .enumerate()
        .map(|(k, extra)| {
            std::thread::spawn(move || {
                let extra: Vec<&str> = extra.iter().map(String::as_str).collect();
                run_and_simulate(&format!("concurrent-{k}"), &extra)
            })
        })
        .collect();
    let results: Vec<_> = handles
        .into_iter()
        .map(|h| h.join().expect("run thread"))
        .collect();
    let ids: Vec<&str> = results
        .iter()
        .map(|(_, _, s, _)| s["execution"]["run_id"].as_str().unwrap())
        .collect();
    assert_ne!(ids[0], ids[1]);
    assert_eq!(results[0].2["agents"], 10);
    assert_eq!(results[1].2["agents"], 12);
    for (_, _, s, _) in &results {
        assert!(e_yhat_t_minus(s) <= 1e-9);
    }
}

#[test]
fn a_paced_run_takes_simulated_time_in_wall_time_and_writes_the_same_files() {
    let dir = tempdir("paced");
    let example = ptbc_ok(&["example"], TIMEOUT);
    let text = String::from_utf8(example.stdout).unwrap();
    assert_eq!(text.matches("t_end = 10.0").count(), 1);
    let checkpoints = "checkpoints = [1.0, 2.0, 2.9, 2.99, 2.999, 3.5, 5.0]";
    assert_eq!(text.matches(checkpoints).count(), 1);
    let short = text
        .replace("t_end = 10.0", "t_end = 2.0")
        .replace(checkpoints, "checkpoints = [1.0]");
    let scen = write_text(&dir, "short.toml", &short);
    let free = dir.join("free").to_string_lossy().to_string();
    let paced = dir.join("paced").to_string_lossy().to_string();
    ptbc_ok(&["run", &scen, "--out", &free, "--quiet"], TIMEOUT);
    ptbc_ok(
        &["run", &scen, "--out", &paced, "--quiet", "--pace", "1"],
        TIMEOUT,
    );
    for f in ["metrics.csv", "trajectory.csv"] {
        assert_same_file(Path::new(&free), Path::new(&paced), f);
    }
    let s = summary(Path::new(&paced));
    assert_eq!(s["status"], "completed", "{s}");
    let phase = s["execution"]["run_phase_s"].as_f64().unwrap();
    let free_phase = summary(Path::new(&free))["execution"]["run_phase_s"]
        .as_f64()
        .unwrap();
    // Every point is released at its own due time (start + t / pace), so a paced run ends when
    // the later of the schedule and the work does: never before 2 s, and not much after both
    // (delays added per point would pile up far beyond). Bound by the unpaced run's own time, not
    // by a wall-clock constant, since the machine may be loaded.
    assert!(
        phase >= 2.0 && phase <= 2.0 + 2.0 * free_phase + 0.5,
        "--pace 1 over 2 simulated seconds took {phase} s of run phase \
         (the same run unpaced: {free_phase} s)"
    );
    assert_nothing_left(&s);
}

/// The run id in `out/run.json`, once the coordinator has written it.
fn wait_for_run_id(out: &Path) -> ptbc_runtime::ipc::RunId {
    let deadline = std::time::Instant::now() + Duration::from_secs(60);
    loop {
        if let Ok(text) = std::fs::read_to_string(out.join("run.json"))
            && let Ok(info) = serde_json::from_str::<serde_json::Value>(&text)
            && let Some(id) = info["run_id"].as_str()
        {
            return id.parse().expect("run id in run.json");
        }
        assert!(
            std::time::Instant::now() < deadline,
            "no run.json in {} within 60 s",
            out.display()
        );
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// `ptbc run --out OUT --quiet --wait-for-readers 1 EXTRA...` on a thread of its own.
fn run_waiting_for_a_reader(
    out: &Path,
    extra: &[&str],
) -> std::thread::JoinHandle<std::process::Output> {
    let out = out.to_string_lossy().to_string();
    let mut args: Vec<String> = ["run", "--out", &out, "--quiet", "--wait-for-readers", "1"]
        .map(String::from)
        .to_vec();
    args.extend(extra.iter().map(|a| a.to_string()));
    std::thread::spawn(move || {
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        ptbc(&args, TIMEOUT)
    })
}

/// `--wait-for-readers 1` with a reader that attaches and never reads: the run holds back
/// once the reader's buffer is full, and fails after --progress-timeout naming the reader,
/// instead of hanging or overwriting its samples.
#[test]
fn a_reader_waited_for_that_never_reads_fails_the_run_by_the_progress_timeout() {
    use ptbc_runtime::ipc::{self, MetricsSubscriber, PeerState, Topology};
    let dir = tempdir("reader-never-reads");
    let out = dir.join("run");
    let started = std::time::Instant::now();
    let run = run_waiting_for_a_reader(&out, &["--progress-timeout", "1"]);
    let id = wait_for_run_id(&out);
    let name = "test-reader-that-never-reads";
    let node = ipc::create_node(id, name).expect("reader node");
    let topo = Topology::ring(2, 2).expect("topology");
    let sub = MetricsSubscriber::create(&node, &topo).expect("metrics subscriber");
    // Leaves once the coordinator has: the launcher then removes everything of the run.
    let deadline = std::time::Instant::now() + Duration::from_secs(120);
    while ipc::list_nodes(id).is_ok_and(|nodes| {
        nodes
            .iter()
            .any(|n| n.name == ipc::COORDINATOR_NODE && n.state == PeerState::Alive)
    }) {
        assert!(std::time::Instant::now() < deadline, "the run did not end");
        std::thread::sleep(Duration::from_millis(5));
    }
    drop(sub);
    drop(node);
    let result = run.join().expect("ptbc run thread");
    let stderr = String::from_utf8_lossy(&result.stderr).into_owned();
    assert_eq!(result.status.code(), Some(1), "{stderr}");
    let s = summary(&out);
    assert_eq!(s["status"], "failed", "{s}");
    let reason = s["reason"].as_str().unwrap_or_default();
    for part in [
        "--wait-for-readers: a metrics reader read nothing for",
        "its buffer of 64 samples is full",
        &format!("node {name} (pid {})", std::process::id()),
        "(--progress-timeout)",
    ] {
        assert!(reason.contains(part), "no {part:?} in {reason:?}");
        assert!(stderr.contains(part), "no {part:?} in stderr {stderr:?}");
    }
    // The run held back: rows past the reader's 64 samples only as far as the clock window
    // (16) had gone.
    let rows = metrics(&out);
    assert!(
        (64..=64 + 16 + 2).contains(&rows.len()),
        "{} rows written",
        rows.len()
    );
    assert!(
        started.elapsed() < Duration::from_secs(60),
        "failing took {:?}",
        started.elapsed()
    );
    assert_nothing_left(&s);
    let _ = std::fs::remove_dir_all(&dir);
}

/// `--wait-for-readers 1` with a reader that attaches, never reads, and is SIGKILLed: its port
/// would hold the run until --progress-timeout; the coordinator removes the dead reader's node
/// instead, says so, and the run completes with every row.
#[test]
fn a_reader_waited_for_that_is_killed_does_not_hold_the_run() {
    use std::io::{BufRead, BufReader};
    use std::process::{Command, Stdio};
    let dir = tempdir("reader-killed");
    let out = dir.join("run");
    let run = run_waiting_for_a_reader(&out, &["--no-plots", "--progress-timeout", "60"]);
    let id = wait_for_run_id(&out);
    let mut reader = Command::new(bin("ptbc-test-reader"))
        .args([id.to_string().as_str(), "test-reader-killed"])
        .stdout(Stdio::piped())
        .spawn()
        .expect("ptbc-test-reader");
    let mut line = String::new();
    let stdout = reader.stdout.take().expect("reader stdout");
    BufReader::new(stdout)
        .read_line(&mut line)
        .expect("reader output");
    assert_eq!(line.trim(), "attached");
    // Whenever it dies, its port keeps the buffer it had: once 64 samples are in it (the
    // run's first 64 grid points), the run is held back, until the dead reader is removed.
    std::thread::sleep(Duration::from_millis(300));
    reader.kill().expect("SIGKILL the reader");
    let _ = reader.wait();
    let result = run.join().expect("ptbc run thread");
    let stderr = String::from_utf8_lossy(&result.stderr).into_owned();
    assert_eq!(result.status.code(), Some(0), "{stderr}");
    assert!(
        stderr.contains("metrics reader node test-reader-killed (pid")
            && stderr.contains("died; its port was removed"),
        "{stderr}"
    );
    let s = summary(&out);
    assert_eq!(s["status"], "completed", "{s}");
    let simulated = dir.join("sim");
    ptbc_ok(
        &[
            "simulate",
            "--out",
            &simulated.to_string_lossy(),
            "--quiet",
            "--no-plots",
        ],
        TIMEOUT,
    );
    assert_eq!(metrics(&out), metrics(&simulated), "every row, as simulate");
    assert_nothing_left(&s);
    let _ = std::fs::remove_dir_all(&dir);
}
