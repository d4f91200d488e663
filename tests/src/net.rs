//! A `ptbc run` under test ([`Net`]) and the processes it starts ([`Proc`]): found as children
//! of the test's own launcher (never by name alone: other runs may be going on on the same
//! machine) and identified by pid *and* start time, so a recycled pid is never mistaken for one
//! of ours. `Net`'s `Drop` kills whatever of its run is still there and removes the run's
//! iceoryx2 files, so a failing test does not leak into the next one.

use crate::{bin, leftovers, spawn_piped, summary};
use ptbc_runtime::ipc::{self, RunId};
use rustix::process::{Pid, Signal, kill_process};
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Deadline for anything that should take seconds; only reached when something hangs.
pub const DEADLINE: Duration = Duration::from_secs(90);

/// A process, identified by pid and start time (clock ticks after boot).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Proc {
    pub pid: i32,
    /// Clock ticks after boot (u64::MAX for a process known only from a summary).
    pub start: u64,
}

/// (state, ppid, start time) from /proc/<pid>/stat.
fn stat(pid: i32) -> Option<(char, i32, u64)> {
    let s = ptbc_runtime::procfs::stat(u32::try_from(pid).ok()?)?;
    Some((s.state, s.ppid, s.start_time))
}

pub fn cmdline(pid: i32) -> Vec<String> {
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
    pub fn of(pid: i32) -> Option<Self> {
        stat(pid).map(|(_, _, start)| Self { pid, start })
    }

    pub fn state(&self) -> Option<char> {
        stat(self.pid)
            .filter(|&(_, _, start)| start == self.start)
            .map(|(s, _, _)| s)
    }

    /// Still executing (a zombie has exited; it only waits to be reaped).
    pub fn running(&self) -> bool {
        self.state().is_some_and(|s| s != 'Z' && s != 'X')
    }

    /// Sends `sig` if the process is still this one (pid and start time just checked).
    pub fn signal(&self, sig: Signal) {
        if self.state().is_some()
            && let Some(pid) = Pid::from_raw(self.pid)
        {
            let _ = kill_process(pid, sig);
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
pub fn children(ppid: i32) -> Vec<(Proc, Vec<String>)> {
    all_pids()
        .into_iter()
        .filter_map(|pid| {
            let (state, parent, start) = stat(pid)?;
            (parent == ppid && state != 'Z').then(|| (Proc { pid, start }, cmdline(pid)))
        })
        .collect()
}

/// Running processes whose command line names run `run_id`.
pub fn processes_of_run(run_id: &str) -> Vec<(Proc, Vec<String>)> {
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
pub fn wait_for(what: &str, timeout: Duration, mut cond: impl FnMut() -> bool) {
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
#[derive(Debug)]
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

    pub fn finish(&mut self) -> String {
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        self.text()
    }
}

/// How a `ptbc run` ended.
#[derive(Debug)]
pub struct Finished {
    pub status: ExitStatus,
    pub stderr: String,
}

impl Finished {
    pub fn code(&self) -> Option<i32> {
        self.status.code()
    }

    /// Asserts the exit code (`None`: killed by a signal), with `what` and stderr if it differs.
    pub fn assert_code(&self, code: Option<i32>, what: &str) {
        assert_eq!(
            self.code(),
            code,
            "{what}: {:?}\n{}",
            self.status,
            self.stderr
        );
    }

    /// Asserts that stderr holds every one of `wants`.
    pub fn assert_stderr_has(&self, wants: &[impl AsRef<str>]) {
        for want in wants {
            let want = want.as_ref();
            assert!(
                self.stderr.contains(want),
                "stderr lacks {want:?}:\n{}",
                self.stderr
            );
        }
    }
}

/// Waits until none of `procs` is running any more; panics with `what` past [`DEADLINE`].
pub fn wait_gone(what: &str, procs: &[Proc]) {
    wait_for(what, DEADLINE, || !procs.iter().any(Proc::running));
}

/// One `ptbc run` and everything it started.
#[derive(Debug)]
pub struct Net {
    child: Child,
    pub launcher: Proc,
    /// The results directory (`--out`).
    pub out: PathBuf,
    stdout: Captured,
    stderr: Captured,
    run_id: Option<String>,
    coordinator: Option<Proc>,
    /// Index = agent number − 1.
    agents: Vec<Proc>,
    /// The test's scratch directory, if the net owns it ([`Net::owning`]).
    scratch: Option<crate::TempDir>,
}

impl Net {
    /// `ptbc run SCENARIO --out OUT --quiet EXTRA...`
    pub fn start(scenario: &str, out: &Path, extra: &[&str]) -> Self {
        let mut cmd = Command::new(bin("ptbc"));
        cmd.arg("run")
            .arg(scenario)
            .arg("--out")
            .arg(out)
            .arg("--quiet")
            .args(extra);
        Self::spawn(cmd, out)
    }

    /// [`Net::start`], then waits until the coordinator and all `agents` agents run and the
    /// coordinator has written `rows` metrics rows: the run is going.
    pub fn going(scenario: &str, out: &Path, extra: &[&str], agents: usize, rows: usize) -> Self {
        let mut net = Self::start(scenario, out, extra);
        net.discover(agents);
        net.wait_rows(rows);
        net
    }

    /// Keeps `dir` (the scenario and results of this net) as long as the net lives.
    pub fn owning(mut self, dir: crate::TempDir) -> Self {
        self.scratch = Some(dir);
        self
    }

    pub fn spawn(mut cmd: Command, out: &Path) -> Self {
        let mut child = spawn_piped(&mut cmd);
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
            scratch: None,
        }
    }

    /// Waits until the coordinator and all `n` agents are running as children of the launcher.
    pub fn discover(&mut self, n: usize) {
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

    pub fn run_id(&self) -> &str {
        self.run_id.as_deref().expect("discover() first")
    }

    pub fn coordinator(&self) -> Proc {
        self.coordinator.expect("discover() first")
    }

    pub fn agent(&self, k: usize) -> Proc {
        self.agents[k - 1]
    }

    /// The agents (agent k at index k − 1), as discovered or adopted.
    pub fn agents(&self) -> &[Proc] {
        &self.agents
    }

    /// The agents and the coordinator.
    pub fn children(&self) -> Vec<Proc> {
        let mut all = self.agents.clone();
        all.extend(self.coordinator);
        all
    }

    pub fn rows(&self) -> usize {
        std::fs::read(self.out.join("metrics.csv"))
            .map(|b| b.iter().filter(|&&c| c == b'\n').count().saturating_sub(1))
            .unwrap_or(0)
    }

    /// Waits until the coordinator has written at least `rows` metrics rows (the run is going).
    pub fn wait_rows(&mut self, rows: usize) {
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

    pub fn is_running(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(None))
    }

    /// Waits for `ptbc run` to end.
    pub fn finish(&mut self) -> Finished {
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

    pub fn summary(&self) -> serde_json::Value {
        summary(&self.out)
    }

    /// For a run too short to watch: take the run id and pids from its summary.
    pub fn adopt_summary(&mut self) {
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
    pub fn assert_nothing_left(&mut self) {
        let id = self.run_id().to_owned();
        let mut ours = self.children();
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
        let mut ours = self.children();
        if let Some(id) = &self.run_id {
            ours.extend(processes_of_run(id).into_iter().map(|(p, _)| p));
        }
        for p in &ours {
            p.signal(Signal::KILL);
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
