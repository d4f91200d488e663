//! Faults (issue 4, parts 1–8 and 11): every way a run can break ends cleanly, says why, keeps
//! what it gathered and leaves nothing behind. Real processes, real signals.
//!
//! Every test owns its processes through [`Net`], whose `Drop` kills whatever of its run is
//! still there and removes the run's iceoryx2 files, so a failing test does not leak into the
//! next one. Processes are found as children of the test's own `ptbc run` (never by name alone:
//! other runs may be going on on the same machine) and are identified by pid *and* start time,
//! so a recycled pid is never mistaken for one of ours.

use ptbc_runtime::ipc::{self, RunId};
use ptbc_tests::*;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Output, Stdio};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

/// Deadline for anything that should take seconds; only reached when something hangs.
const DEADLINE: Duration = Duration::from_secs(90);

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
    write(dir, name, &text)
}

/// About 42 000 grid points: far longer than any test lets it run before breaking it.
fn long_scenario(dir: &Path) -> String {
    paper_with_dt(dir, "long.toml", 0.0002)
}

/// About 14 000 grid points: a few seconds, long enough to do things to it while it runs.
fn medium_scenario(dir: &Path) -> String {
    paper_with_dt(dir, "medium.toml", 0.001)
}

fn write(dir: &Path, name: &str, text: &str) -> String {
    let p = dir.join(name);
    std::fs::write(&p, text).expect("write scenario");
    p.to_string_lossy().into_owned()
}

fn now_unix() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .expect("clock after 1970")
        .as_secs_f64()
}

// ---------------------------------------------------------------------------------------------
// Processes
// ---------------------------------------------------------------------------------------------

/// A process, identified by pid and start time (clock ticks after boot).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Proc {
    pid: i32,
    start: u64,
}

/// (state, ppid, start time) from /proc/<pid>/stat.
fn stat(pid: i32) -> Option<(char, i32, u64)> {
    let s = ptbc_runtime::procfs::stat(u32::try_from(pid).ok()?)?;
    Some((s.state, s.ppid, s.start_time))
}

fn cmdline(pid: i32) -> Vec<String> {
    std::fs::read(format!("/proc/{pid}/cmdline"))
        .map(|b| {
            b.split(|&c| c == 0)
                .filter(|s| !s.is_empty())
                .map(|s| String::from_utf8_lossy(s).into_owned())
                .collect()
        })
        .unwrap_or_default()
}

impl Proc {
    fn of(pid: i32) -> Option<Self> {
        stat(pid).map(|(_, _, start)| Self { pid, start })
    }

    fn state(&self) -> Option<char> {
        stat(self.pid)
            .filter(|&(_, _, start)| start == self.start)
            .map(|(s, _, _)| s)
    }

    /// Still executing (a zombie has exited; it only waits to be reaped).
    fn running(&self) -> bool {
        self.state().is_some_and(|s| s != 'Z' && s != 'X')
    }

    fn signal(&self, sig: i32) {
        if self.state().is_some() {
            // SAFETY: plain syscall; pid and start time were just checked to be ours.
            unsafe { libc::kill(self.pid, sig) };
        }
    }
}

fn all_pids() -> Vec<i32> {
    std::fs::read_dir("/proc")
        .map(|rd| {
            rd.flatten()
                .filter_map(|e| e.file_name().to_str()?.parse().ok())
                .collect()
        })
        .unwrap_or_default()
}

/// Running children of `ppid` with their command lines.
fn children(ppid: i32) -> Vec<(Proc, Vec<String>)> {
    all_pids()
        .into_iter()
        .filter_map(|pid| {
            let (state, parent, start) = stat(pid)?;
            (parent == ppid && state != 'Z').then(|| (Proc { pid, start }, cmdline(pid)))
        })
        .collect()
}

/// Running processes whose command line names run `run_id`.
fn processes_of_run(run_id: &str) -> Vec<(Proc, Vec<String>)> {
    all_pids()
        .into_iter()
        .filter_map(|pid| {
            let args = cmdline(pid);
            let named = args
                .windows(2)
                .any(|w| w[0] == "--run-id" && w[1] == run_id);
            let p = Proc::of(pid)?;
            (named && p.running()).then_some((p, args))
        })
        .collect()
}

fn arg_after<'a>(args: &'a [String], flag: &str) -> Option<&'a str> {
    args.windows(2)
        .find(|w| w[0] == flag)
        .map(|w| w[1].as_str())
}

/// Waits until `cond` holds, polling; panics with `what` after `timeout`.
fn wait_for(what: &str, timeout: Duration, mut cond: impl FnMut() -> bool) {
    let start = Instant::now();
    while !cond() {
        assert!(
            start.elapsed() < timeout,
            "timed out after {timeout:?}: {what}"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
}

// ---------------------------------------------------------------------------------------------
// A `ptbc run` under test
// ---------------------------------------------------------------------------------------------

/// Output of a child, gathered on a thread so a full pipe never blocks it.
struct Captured {
    buf: Arc<Mutex<Vec<u8>>>,
    thread: Option<JoinHandle<()>>,
}

impl Captured {
    fn new(mut r: impl Read + Send + 'static) -> Self {
        let buf = Arc::new(Mutex::new(Vec::new()));
        let b = Arc::clone(&buf);
        let thread = std::thread::spawn(move || {
            let mut chunk = [0u8; 4096];
            while let Ok(k) = r.read(&mut chunk) {
                if k == 0 {
                    break;
                }
                b.lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .extend_from_slice(&chunk[..k]);
            }
        });
        Self {
            buf,
            thread: Some(thread),
        }
    }

    fn text(&self) -> String {
        String::from_utf8_lossy(&self.buf.lock().unwrap_or_else(|e| e.into_inner())).into_owned()
    }

    fn finish(&mut self) -> String {
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        self.text()
    }
}

/// How a `ptbc run` ended.
struct Finished {
    status: ExitStatus,
    stderr: String,
}

impl Finished {
    fn code(&self) -> Option<i32> {
        self.status.code()
    }
}

/// One `ptbc run` and everything it started.
struct Net {
    child: Child,
    launcher: Proc,
    out: PathBuf,
    stdout: Captured,
    stderr: Captured,
    run_id: Option<String>,
    coordinator: Option<Proc>,
    /// Index = agent number − 1.
    agents: Vec<Proc>,
}

impl Net {
    /// `ptbc run SCENARIO --out OUT --quiet EXTRA...`
    fn start(scenario: &str, out: &Path, extra: &[&str]) -> Self {
        let mut cmd = Command::new(bin("ptbc"));
        cmd.arg("run")
            .arg(scenario)
            .arg("--out")
            .arg(out)
            .arg("--quiet")
            .args(extra);
        Self::spawn(cmd, out)
    }

    fn spawn(mut cmd: Command, out: &Path) -> Self {
        let mut child = cmd
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn ptbc run");
        let pid = child.id() as i32;
        let launcher = Proc::of(pid).unwrap_or(Proc { pid, start: 0 });
        let stdout = Captured::new(child.stdout.take().expect("stdout piped"));
        let stderr = Captured::new(child.stderr.take().expect("stderr piped"));
        Self {
            child,
            launcher,
            out: out.to_path_buf(),
            stdout,
            stderr,
            run_id: None,
            coordinator: None,
            agents: Vec::new(),
        }
    }

    /// Waits until the coordinator and all `n` agents are running as children of the launcher.
    fn discover(&mut self, n: usize) {
        let pid = self.launcher.pid;
        let start = Instant::now();
        let found = loop {
            if let Ok(Some(status)) = self.child.try_wait() {
                panic!(
                    "ptbc run ended ({status}) before all its processes were seen:\n{}",
                    self.stderr.text()
                );
            }
            let found = children(pid);
            let agents = found
                .iter()
                .filter(|(_, a)| a.first().is_some_and(|p| p.ends_with("ptbc-agent")))
                .count();
            let coordinators = found
                .iter()
                .filter(|(_, a)| a.first().is_some_and(|p| p.ends_with("ptbc-coordinator")))
                .count();
            if agents == n && coordinators == 1 {
                break found;
            }
            assert!(
                start.elapsed() < DEADLINE,
                "only {agents} agents and {coordinators} coordinators of {n} appeared: {found:?}"
            );
            std::thread::sleep(Duration::from_millis(10));
        };
        let mut agents = vec![None; n];
        for (p, args) in &found {
            if let Some(id) = arg_after(args, "--run-id") {
                self.run_id = Some(id.to_owned());
            }
            if args[0].ends_with("ptbc-coordinator") {
                self.coordinator = Some(*p);
            } else if let Some(k) = arg_after(args, "--agent").and_then(|k| k.parse::<usize>().ok())
            {
                agents[k - 1] = Some(*p);
            }
        }
        self.agents = agents
            .into_iter()
            .map(|a| a.expect("every agent number seen once"))
            .collect();
        assert!(
            self.run_id.is_some(),
            "no --run-id on the children: {found:?}"
        );
    }

    fn run_id(&self) -> &str {
        self.run_id.as_deref().expect("discover() first")
    }

    fn coordinator(&self) -> Proc {
        self.coordinator.expect("discover() first")
    }

    fn agent(&self, k: usize) -> Proc {
        self.agents[k - 1]
    }

    fn rows(&self) -> usize {
        std::fs::read(self.out.join("metrics.csv"))
            .map(|b| b.iter().filter(|&&c| c == b'\n').count().saturating_sub(1))
            .unwrap_or(0)
    }

    /// Waits until the coordinator has written at least `rows` metrics rows (the run is going).
    fn wait_rows(&mut self, rows: usize) {
        let start = Instant::now();
        while self.rows() < rows {
            if let Ok(Some(status)) = self.child.try_wait() {
                panic!(
                    "ptbc run ended ({status}) after {} rows, before {rows}:\n{}",
                    self.rows(),
                    self.stderr.text()
                );
            }
            assert!(
                start.elapsed() < DEADLINE,
                "no {rows} rows after {DEADLINE:?}"
            );
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    fn is_running(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(None))
    }

    /// Waits for `ptbc run` to end.
    fn finish(&mut self) -> Finished {
        let start = Instant::now();
        let status = loop {
            if let Some(s) = self.child.try_wait().expect("try_wait") {
                break s;
            }
            assert!(
                start.elapsed() < DEADLINE,
                "ptbc run did not end within {DEADLINE:?}:\n{}",
                self.stderr.text()
            );
            std::thread::sleep(Duration::from_millis(10));
        };
        // Stdout is drained (a full pipe would block the launcher) but not looked at: the
        // tests run with --quiet and read the result files.
        let _ = self.stdout.finish();
        Finished {
            status,
            stderr: self.stderr.finish(),
        }
    }

    fn summary(&self) -> serde_json::Value {
        summary(&self.out)
    }

    /// For a run too short to watch: take the run id and pids from its summary.
    fn adopt_summary(&mut self) {
        let s = self.summary();
        let exec = &s["execution"];
        if self.run_id.is_none() {
            self.run_id = exec["run_id"].as_str().map(str::to_owned);
        }
        // The launcher reaped them before it ended, so a process with such a pid now is
        // someone else's; leftovers of this run are still found by their --run-id.
        let gone = |pid: i32| Proc {
            pid,
            start: u64::MAX,
        };
        if self.coordinator.is_none() {
            self.coordinator = exec["coordinator_pid"].as_i64().map(|p| gone(p as i32));
        }
        if self.agents.is_empty() {
            self.agents = exec["agent_pids"]
                .as_array()
                .map(|a| {
                    a.iter()
                        .filter_map(|p| p.as_i64())
                        .map(|p| gone(p as i32))
                        .collect()
                })
                .unwrap_or_default();
        }
    }

    /// Part 11: no process of the run is left and no iceoryx2 file of its prefix.
    fn assert_nothing_left(&mut self) {
        let id = self.run_id().to_owned();
        let mut ours: Vec<Proc> = self.agents.clone();
        ours.extend(self.coordinator);
        ours.push(self.launcher);
        // Orphans of a killed launcher are reaped by init, which may take a moment.
        let settle = Instant::now() + Duration::from_secs(5);
        while Instant::now() < settle
            && (ours.iter().any(Proc::running) || !processes_of_run(&id).is_empty())
        {
            std::thread::sleep(Duration::from_millis(20));
        }
        for p in &ours {
            assert!(
                !p.running(),
                "process {} of run {id} is still running ({:?})",
                p.pid,
                cmdline(p.pid)
            );
        }
        let others = processes_of_run(&id);
        assert!(others.is_empty(), "processes of run {id} left: {others:?}");
        let left = leftovers(&id);
        assert!(left.is_empty(), "run {id} left {left:?}");
    }
}

impl Drop for Net {
    fn drop(&mut self) {
        // Whatever happened in the test: nothing of this run survives it.
        let mut ours: Vec<Proc> = self.agents.clone();
        ours.extend(self.coordinator);
        if let Some(id) = &self.run_id {
            ours.extend(processes_of_run(id).into_iter().map(|(p, _)| p));
        }
        for p in &ours {
            p.signal(libc::SIGKILL);
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
        let end = Instant::now() + Duration::from_secs(5);
        while ours.iter().any(Proc::running) && Instant::now() < end {
            std::thread::sleep(Duration::from_millis(10));
        }
        if let Some(run) = self
            .run_id
            .as_deref()
            .and_then(|id| id.parse::<RunId>().ok())
        {
            let _ = ipc::cleanup_dead_nodes(run);
            let _ = ipc::remove_run_resources(run);
        }
    }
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
    let dir = tempdir("fault-kill-agent");
    let scenario = long_scenario(&dir);
    let mut net = Net::start(&scenario, &dir.join("out"), &["--wait", "block"]);
    net.discover(10);
    net.wait_rows(300);
    let victim = net.agent(3);
    let killed_at = now_unix();
    victim.signal(libc::SIGKILL);
    let end = net.finish();

    assert_eq!(end.code(), Some(1), "ptbc run must fail: {}", end.stderr);
    let s = assert_stopped_with(
        &net,
        "failed",
        &["agent 3", &format!("pid {}", victim.pid), "died", "t = "],
    );
    let reason = s["reason"].as_str().unwrap_or_default();
    assert!(
        end.stderr.contains(&format!("ptbc run: error: {reason}")),
        "ptbc run must print the reason: {}",
        end.stderr
    );
    let detected = s["execution"]["stopped_at_unix_s"]
        .as_f64()
        .expect("stopped_at_unix_s");
    let latency = detected - killed_at;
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
    let dir = tempdir("fault-stop-agent");
    let scenario = long_scenario(&dir);
    let mut net = Net::start(
        &scenario,
        &dir.join("out"),
        &["--wait", "block", "--progress-timeout", "2"],
    );
    net.discover(10);
    net.wait_rows(300);
    let victim = net.agent(5);
    let stopped_at = now_unix();
    victim.signal(libc::SIGSTOP);
    let end = net.finish();
    // Nothing may stay stopped behind us, whatever the outcome.
    victim.signal(libc::SIGCONT);
    victim.signal(libc::SIGKILL);

    assert_eq!(end.code(), Some(1), "ptbc run must fail: {}", end.stderr);
    let s = assert_stopped_with(
        &net,
        "failed",
        &[
            "no progress",
            &format!("agent 5 (pid {}) is stopped", victim.pid),
            "t = ",
        ],
    );
    assert!(
        end.stderr.contains("ptbc run: error: no progress"),
        "{}",
        end.stderr
    );
    let detected = s["execution"]["stopped_at_unix_s"]
        .as_f64()
        .expect("stopped_at_unix_s");
    let after = detected - stopped_at;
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
    let dir = tempdir("fault-kill-coordinator");
    let scenario = long_scenario(&dir);
    let mut net = Net::start(&scenario, &dir.join("out"), &["--wait", "block"]);
    net.discover(10);
    net.wait_rows(300);
    let killed = Instant::now();
    net.coordinator().signal(libc::SIGKILL);
    let agents = net.agents.clone();
    wait_for("every agent exits", DEADLINE, || {
        !agents.iter().any(Proc::running)
    });
    let all_gone = killed.elapsed();
    // The launcher would kill them only after 3 s; before that they went by themselves.
    assert!(
        all_gone < Duration::from_secs(2),
        "agents took {all_gone:?} to exit after the coordinator was killed (must be < 2 s)"
    );
    let end = net.finish();
    assert_eq!(end.code(), Some(1), "ptbc run must fail: {}", end.stderr);
    for want in [
        "ptbc run: error: the coordinator died",
        "SIGKILL",
        "all 10 agents stopped on their own",
    ] {
        assert!(
            end.stderr.contains(want),
            "stderr lacks {want:?}:\n{}",
            end.stderr
        );
    }
    for k in 1..=10 {
        assert!(
            end.stderr
                .contains(&format!("ptbc-agent {k}: error: the coordinator is gone")),
            "agent {k} must say why it stopped:\n{}",
            end.stderr
        );
    }
    // What the coordinator gathered up to its death is on disk (flushed as it goes).
    assert!(
        metrics_rows(&net.out) >= 300,
        "rows lost: {}",
        metrics_rows(&net.out)
    );
    assert!(!net.out.join("summary.json").exists());
    net.assert_nothing_left();
}

#[test]
fn coordinator_stopped_mid_run_is_killed_by_ptbc_run_after_the_progress_deadline() {
    let dir = tempdir("fault-stop-coordinator");
    let scenario = long_scenario(&dir);
    let mut net = Net::start(
        &scenario,
        &dir.join("out"),
        &["--wait", "block", "--progress-timeout", "2"],
    );
    net.discover(10);
    net.wait_rows(300);
    let coordinator = net.coordinator();
    coordinator.signal(libc::SIGSTOP);
    let end = net.finish();
    coordinator.signal(libc::SIGKILL);
    assert_eq!(end.code(), Some(1), "{}", end.stderr);
    for want in [
        format!(
            "ptbc run: error: the coordinator (pid {}) is stopped (SIGSTOP)",
            coordinator.pid
        ),
        "so ptbc run killed it".to_owned(),
        "all 10 agents stopped on their own".to_owned(),
    ] {
        assert!(
            end.stderr.contains(&want),
            "stderr lacks {want:?}:\n{}",
            end.stderr
        );
    }
    assert!(metrics_rows(&net.out) >= 300);
    net.assert_nothing_left();
}

// ---------------------------------------------------------------------------------------------
// 4. SIGINT / SIGTERM to `ptbc run`
// ---------------------------------------------------------------------------------------------

fn interrupt_with(sig: i32, name: &str) {
    let dir = tempdir(&format!("fault-{name}"));
    let scenario = long_scenario(&dir);
    let mut net = Net::start(&scenario, &dir.join("out"), &["--wait", "block"]);
    net.discover(10);
    net.wait_rows(300);
    net.launcher.signal(sig);
    let end = net.finish();
    assert_eq!(
        end.code(),
        Some(128 + sig),
        "ptbc run must exit with 128 + {sig} after stopping in order: {:?}\n{}",
        end.status,
        end.stderr
    );
    assert_stopped_with(&net, "interrupted", &[&format!("signal {sig}")]);
    assert!(
        end.stderr.contains("ptbc run: interrupted by signal"),
        "{}",
        end.stderr
    );
    net.assert_nothing_left();
}

#[test]
fn sigint_to_ptbc_run_stops_everything_and_flushes_with_exit_130() {
    interrupt_with(libc::SIGINT, "sigint");
}

#[test]
fn sigterm_to_ptbc_run_stops_everything_and_flushes_with_exit_143() {
    interrupt_with(libc::SIGTERM, "sigterm");
}

#[test]
fn sigkill_of_ptbc_run_alone_still_stops_the_run_in_order_and_leaves_nothing() {
    let dir = tempdir("fault-kill-launcher");
    let scenario = long_scenario(&dir);
    let mut net = Net::start(&scenario, &dir.join("out"), &["--wait", "block"]);
    net.discover(10);
    net.wait_rows(300);
    net.launcher.signal(libc::SIGKILL);
    let end = net.finish();
    assert_eq!(end.status.code(), None, "the launcher was killed");
    // Its children got SIGTERM through their parent-death signal: the coordinator stopped the
    // agents, wrote what it had and, finding itself alone, removed the run's files.
    let mut ours = net.agents.clone();
    ours.push(net.coordinator());
    wait_for("the orphaned run stops", DEADLINE, || {
        !ours.iter().any(Proc::running)
    });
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
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    for want in [
        format!("no coordinator of run {run} answered within 1"),
        "check --run-id".to_owned(),
    ] {
        assert!(err.contains(&want), "stderr lacks {want:?}: {err}");
    }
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
    let mut net = Net::start(&scenario, &out, &["--wait", "block"]);
    net.discover(10);
    net.wait_rows(100);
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
    assert_eq!(
        end.code(),
        Some(0),
        "the run must go on unharmed: {}",
        end.stderr
    );
    let s = net.summary();
    assert_eq!(s["status"], "completed", "{s}");
    let sim = dir.join("simulate");
    let sim_s = sim.to_string_lossy().into_owned();
    let o = ptbc_out(&["simulate", &scenario, "--out", &sim_s, "--quiet"]);
    assert!(o.status.success(), "{}", text(&o.stderr));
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
    write(dir, "blow-up.toml", &text)
}

#[test]
fn non_finite_value_stops_run_and_simulate_naming_agent_step_t_and_quantity() {
    let dir = tempdir("fault-non-finite");
    let scenario = blow_up_scenario(&dir);

    let sim = dir.join("simulate");
    let sim_s = sim.to_string_lossy().into_owned();
    let o = ptbc_out(&["simulate", &scenario, "--out", &sim_s, "--quiet"]);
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
    assert_eq!(end.code(), Some(1), "{}", end.stderr);
    let s = assert_stopped_with(
        &net,
        "failed",
        &["agent ", "computed a non-finite x[1]", " at step ", "(t = "],
    );
    let reason = s["reason"].as_str().unwrap_or_default();
    assert!(
        end.stderr.contains(&format!("ptbc run: error: {reason}")),
        "{}",
        end.stderr
    );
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
    let mut dead = Net::start(&long, &dir.join("dead"), &["--wait", "block"]);
    dead.discover(10);
    dead.wait_rows(200);
    let dead_id = dead.run_id().to_owned();
    // kill -9 of every process of the run at once: nobody gets to clean up.
    let mut all = dead.agents.clone();
    all.push(dead.coordinator());
    all.push(dead.launcher);
    for p in &all {
        p.signal(libc::SIGKILL);
    }
    let killed = Instant::now();
    let _ = dead.finish();
    wait_for("the killed run's processes are gone", DEADLINE, || {
        !all.iter().any(Proc::running)
    });
    assert!(
        !leftovers(&dead_id).is_empty(),
        "kill -9 left nothing behind, so this test shows nothing"
    );

    // The next run starts and succeeds next to the stale files.
    let medium = medium_scenario(&dir);
    let out = dir.join("next");
    let mut next = Net::start(&medium, &out, &["--wait", "block"]);
    next.discover(10);
    next.wait_rows(100);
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
    assert_eq!(
        end.code(),
        Some(0),
        "the next run must succeed: {}",
        end.stderr
    );
    assert_eq!(next.summary()["status"], "completed");
    let sim = dir.join("simulate");
    let sim_s = sim.to_string_lossy().into_owned();
    let o = ptbc_out(&["simulate", &medium, "--out", &sim_s, "--quiet"]);
    assert!(o.status.success(), "{}", text(&o.stderr));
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
    let err = text(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    for want in [
        "10 agents do not fit this machine's limits",
        "RLIMIT_NOFILE",
        "ulimit -n",
        "hard limit",
    ] {
        assert!(err.contains(want), "stderr lacks {want:?}: {err}");
    }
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
    let scenario = write(&dir, "n3.toml", &random_balanced_scenario(3, 11, 3.2));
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
    let scenario = write(&dir, "million.toml", &text_);
    let out = dir.join("out");
    let out_s = out.to_string_lossy().into_owned();

    let start = Instant::now();
    let o = ptbc_out(&["run", &scenario, "--out", &out_s]);
    let took = start.elapsed();
    let err = text(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    for want in [
        "1000000 agents do not fit this machine's limits",
        "at most 4096 agents",
        "RLIMIT_NOFILE",
        "ulimit",
    ] {
        assert!(err.contains(want), "stderr lacks {want:?}: {err}");
    }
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
