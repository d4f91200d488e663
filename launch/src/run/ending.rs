//! The end of a run: the agents' own exits (or their killing), the last kill of the process
//! group, and the removal of the run's iceoryx2 files.

use super::spawn::Launched;
use anyhow::{Result, anyhow};
use ptbc_runtime::ipc::{self, RunId};
use ptbc_runtime::procfs;
use rustix::process::{Pid, Signal, kill_process, kill_process_group};
use std::os::unix::process::ExitStatusExt;
use std::process::ExitStatus;
use std::time::{Duration, Instant};

/// How long agents get to exit on their own after the coordinator has ended.
const AGENT_GRACE: Duration = Duration::from_secs(3);

/// How the agents ended after the coordinator did.
pub struct AgentsEnded {
    pub n: usize,
    /// Agents that exited by themselves, and the latest time one of them was seen gone.
    pub on_their_own: usize,
    pub within: Duration,
    /// Agents the launcher had to kill (stopped, or still running after the grace period).
    pub killed: Vec<usize>,
    pub failures: Vec<String>,
}

impl AgentsEnded {
    pub fn describe(&self) -> String {
        if self.killed.is_empty() {
            format!(
                "all {} agents stopped on their own within {:.2} s",
                self.n,
                self.within.as_secs_f64()
            )
        } else {
            let ids: Vec<String> = self.killed.iter().map(usize::to_string).collect();
            format!(
                "{} of {} agents stopped on their own; agent(s) {} did not and were killed",
                self.on_their_own,
                self.n,
                ids.join(", ")
            )
        }
    }
}

/// Agents stop on the coordinator's final or abort entry, or notice its death themselves; a
/// stopped (SIGSTOP) agent never can, so it is killed at once instead of after the grace.
pub async fn wait_for_agents(l: &mut Launched) -> AgentsEnded {
    let start = Instant::now();
    let mut ended = AgentsEnded {
        n: l.agents.len(),
        on_their_own: 0,
        within: Duration::ZERO,
        killed: Vec::new(),
        failures: Vec::new(),
    };
    let numbers = l.numbers.clone();
    let number = |i: usize| numbers.get(i).copied().unwrap_or(i + 1);
    for (i, a) in l.agents.iter_mut().enumerate() {
        if let Some(pid) = a.id()
            && procfs::stat(pid).is_some_and(|s| s.is_stopped())
        {
            signal_process(pid, Signal::KILL);
            ended.killed.push(number(i));
            ended.failures.push(format!(
                "agent {} was stopped (SIGSTOP) and was killed",
                number(i)
            ));
        }
    }
    let deadline = tokio::time::Instant::now() + AGENT_GRACE;
    for (i, a) in l.agents.iter_mut().enumerate() {
        if ended.killed.contains(&number(i)) {
            let _ = a.wait().await;
            continue;
        }
        match tokio::time::timeout_at(deadline, a.wait()).await {
            Ok(Ok(s)) => {
                ended.on_their_own += 1;
                ended.within = start.elapsed();
                if !s.success() {
                    ended
                        .failures
                        .push(format!("agent {} exited with {}", number(i), describe(s)));
                }
            }
            Ok(Err(e)) => ended.failures.push(format!("agent {}: {e}", number(i))),
            Err(_) => {
                ended.killed.push(number(i));
                ended.failures.push(format!(
                    "agent {} did not exit within {:?} and was killed",
                    number(i),
                    AGENT_GRACE
                ));
            }
        }
    }
    ended
}

/// How long the link to the other hosts gets, after the local agents ended, to hear that the
/// remote ones have (it gives up after three link timeouts itself).
const LINK_GRACE: Duration = Duration::from_secs(8);

/// Waits for `ptbc-host link` of a run with `--hosts`; its failure (already explained on
/// stderr, naming the host) becomes one of the run's failures.
pub async fn wait_for_link(l: &mut Launched, ended: &mut AgentsEnded) {
    let Some(link) = l.link.as_mut() else {
        return;
    };
    match tokio::time::timeout(LINK_GRACE, link.wait()).await {
        Ok(Ok(s)) if s.success() => {}
        Ok(Ok(s)) => ended.failures.push(format!(
            "the link to the other hosts (ptbc-host) exited with {}",
            describe(s)
        )),
        Ok(Err(e)) => ended
            .failures
            .push(format!("the link to the other hosts: {e}")),
        Err(_) => {
            let _ = link.start_kill();
            let _ = link.wait().await;
            ended.failures.push(format!(
                "the link to the other hosts did not end within {LINK_GRACE:?} and was killed"
            ));
        }
    }
}

pub fn describe(s: ExitStatus) -> String {
    let name = |sig: i32| {
        [
            (Signal::KILL, " (SIGKILL)"),
            (Signal::TERM, " (SIGTERM)"),
            (Signal::INT, " (SIGINT)"),
            (Signal::SEGV, " (SIGSEGV)"),
            (Signal::ABORT, " (SIGABRT)"),
            (Signal::BUS, " (SIGBUS)"),
        ]
        .iter()
        .find(|(s, _)| s.as_raw() == sig)
        .map_or("", |(_, n)| n)
    };
    match (s.code(), s.signal()) {
        (Some(c), _) => format!("exit code {c}"),
        (None, Some(sig)) => format!("killed by signal {sig}{}", name(sig)),
        _ => "unknown status".into(),
    }
}

/// `sig` to our child `pid`; one that is already gone is no error here.
pub fn signal_process(pid: u32, sig: Signal) {
    if let Some(pid) = i32::try_from(pid).ok().and_then(Pid::from_raw) {
        let _ = kill_process(pid, sig);
    }
}

/// SIGKILL to the process group the launcher created for the run.
fn kill_group(pgid: i32) {
    if pgid > 0
        && let Some(pgid) = Pid::from_raw(pgid)
    {
        let _ = kill_process_group(pgid, Signal::KILL);
    }
}

/// First signal: passed on to the coordinator, which stops the run in order. Second: kill all.
pub fn forward(l: &mut Launched, pgid: i32, sig: Signal, seen: &mut Option<i32>) {
    if seen.is_some() {
        kill_group(pgid);
        return;
    }
    *seen = Some(sig.as_raw());
    if let Some(pid) = l.coordinator.id() {
        signal_process(pid, sig);
    }
}

pub async fn terminate_all(l: &mut Launched, pgid: i32) {
    // The group holds only processes this launcher started.
    kill_group(pgid);
    let _ = l.coordinator.wait().await;
    for a in &mut l.agents {
        let _ = a.wait().await;
    }
}

/// How long the end of a run waits for outside readers (examples/python/live_metrics.py,
/// `iox2`) to leave: while one is attached the run's files cannot be removed, and if it left
/// after the removal it would leave iceoryx2's management segment of the run behind.
const READER_GRACE: Duration = Duration::from_secs(2);

pub fn cleanup(run: RunId) -> Result<()> {
    let _ = ipc::cleanup_dead_nodes(run);
    let deadline = Instant::now() + READER_GRACE;
    loop {
        match ipc::remove_run_resources(run) {
            Err(ipc::CleanupError::RunAlive { .. }) if Instant::now() < deadline => {
                std::thread::sleep(Duration::from_millis(20));
            }
            Err(ipc::CleanupError::RunAlive { nodes, .. }) => {
                let left = ipc::list_run_files(run).map_or(0, |f| f.len());
                let which = if nodes.0.len() == 1 {
                    "that process has"
                } else {
                    "those have"
                };
                return Err(anyhow!(
                    "{nodes} still attached {} s after the run ended, so the run's {left} files \
                     stay in /dev/shm and the iceoryx2 root: `ptbc clean` removes them once {which} \
                     exited",
                    READER_GRACE.as_secs()
                ));
            }
            r => return r.map(|_| ()).map_err(|e| anyhow!(e)),
        }
    }
}
