//! Peer watch: which agent processes are admitted, alive, stopped or hung, which gave up and
//! where, and the deadlines (progress timeout, drain grace) that turn silence into a verdict.

use crate::clock_window::ClockWindow;
use crate::stop::{Stop, agent_label};
use ptbc_runtime::bootstrap;
use ptbc_runtime::ipc::{self, PeerState, RunId};
use ptbc_runtime::procfs;
use std::time::{Duration, Instant};

/// After an agent gave up, how long the coordinator still waits for the other agents'
/// telemetry of the points before (it is normally there within microseconds).
const DRAIN_GRACE: Duration = Duration::from_secs(1);

/// The first agent (by step) that gave up.
#[derive(Debug, Clone, Copy)]
pub struct Failing {
    pub agent: u32,
    pub pid: u32,
    pub code: u32,
    pub step: u64,
}

#[derive(Debug)]
pub struct PeerWatch {
    run: RunId,
    /// Each agent's pid once admitted (0 before).
    pub pids: Vec<u32>,
    progress_timeout: Duration,
    /// The last grid point collected or abort received.
    last_progress: Instant,
    /// Step at which each agent gave up, if it did.
    aborted_at: Vec<Option<u64>>,
    failing: Option<Failing>,
}

impl PeerWatch {
    pub fn new(run: RunId, n: usize, progress_timeout: Duration) -> Self {
        Self {
            run,
            pids: vec![0; n],
            progress_timeout,
            last_progress: Instant::now(),
            aborted_at: vec![None; n],
            failing: None,
        }
    }

    pub fn progress_timeout(&self) -> Duration {
        self.progress_timeout
    }

    /// Something moved: the progress deadline starts again.
    pub fn progress(&mut self) {
        self.last_progress = Instant::now();
    }

    /// Agent `agent` gave up at `step`.
    pub fn gave_up(&mut self, f: Failing) {
        self.progress();
        if let Some(slot) = self.aborted_at.get_mut(f.agent as usize) {
            *slot = Some(slot.map_or(f.step, |s| s.min(f.step)));
        }
        if self.failing.is_none_or(|g| f.step < g.step) {
            self.failing = Some(f);
        }
    }

    pub fn failing(&self) -> Option<Failing> {
        self.failing
    }

    /// Agent i has shown it finished grid point `done`: by giving up at a later step.
    pub fn gave_up_after(&self, i: usize, done: u64) -> bool {
        self.aborted_at[i].is_some_and(|s| s > done)
    }

    /// The run's end because `f` gave up.
    pub fn agent_gave_up(&self, f: &Failing, points: &ClockWindow) -> Stop {
        let t = usize::try_from(f.step)
            .ok()
            .and_then(|k| points.entry(k))
            .map_or(f64::NAN, |e| e.t);
        Stop::Failed(format!(
            "{} {} at step {} (t = {t}); the run stopped there",
            agent_label(f.agent, self.pids.len(), f.pid),
            bootstrap::describe_abort_code(f.code),
            f.step
        ))
    }

    /// After a quiet slice while an agent has given up: the run is going down, and what is
    /// still on its way gets a moment (the agents that gave up have left, so their nodes are
    /// no sign of death). `Err` once that moment is over.
    pub fn drain(&self, f: &Failing, points: &ClockWindow) -> Result<(), Stop> {
        if self.last_progress.elapsed() > DRAIN_GRACE {
            return Err(self.agent_gave_up(f, points));
        }
        Ok(())
    }

    /// During start-up: an admitted agent whose process died fails the run at once instead of
    /// after the start-up timeout.
    pub fn check_admitted_alive(&self) -> Result<(), Stop> {
        let nodes = ipc::list_nodes(self.run).map_err(|e| Stop::Failed(format!("{e}")))?;
        for (i, &pid) in self.pids.iter().enumerate() {
            if pid == 0 {
                continue;
            }
            let name = ipc::agent_node_name(i as u32);
            let dead = nodes.iter().any(|nd| {
                nd.name == name && nd.pid == Some(pid as i32) && nd.state == PeerState::Dead
            });
            if dead {
                return Err(Stop::Failed(format!(
                    "agent {} (pid {pid}) died during start-up (its iceoryx2 node is dead: killed or crashed)",
                    i + 1
                )));
            }
        }
        Ok(())
    }

    /// After a quiet slice: a dead agent fails the run at once, a live one that has not
    /// reported for the progress timeout counts as hung. Every agent is checked, not only those
    /// missing from the current grid point (`have`): a peer that died after its report stalls
    /// the others.
    pub fn check_peers(
        &self,
        have: &[bool],
        collecting: usize,
        points: &ClockWindow,
    ) -> Result<(), Stop> {
        let quiet = self.last_progress.elapsed();
        let nodes = ipc::list_nodes(self.run).map_err(|e| Stop::Failed(format!("{e}")))?;
        let at = match points.entry(collecting) {
            Some(e) => format!("at step {} (t = {})", e.index, e.t),
            None => "before the first grid point".to_string(),
        };
        let noticed = format!(
            "noticed {:.2} s after the last grid point was collected",
            quiet.as_secs_f64()
        );
        for (i, &pid) in self.pids.iter().enumerate() {
            let name = ipc::agent_node_name(i as u32);
            // Match on the pid too: a hand-started process may carry the same node name.
            let state = nodes
                .iter()
                .filter(|nd| nd.name == name && (pid == 0 || nd.pid == Some(pid as i32)))
                .map(|nd| nd.state)
                .max_by_key(|&s| s == PeerState::Alive);
            let gone = match state {
                Some(PeerState::Dead) => {
                    Some("died: its iceoryx2 node is dead (the process was killed or crashed)")
                }
                None if quiet > Duration::from_secs(1) => {
                    Some("left the run: its iceoryx2 node is gone")
                }
                _ => None,
            };
            if let Some(how) = gone {
                return Err(Stop::Failed(format!(
                    "agent {} (pid {pid}) {how} {at}; {noticed}; the run stopped there",
                    i + 1
                )));
            }
        }
        if quiet > self.progress_timeout {
            return Err(self.no_progress(have, quiet, &at));
        }
        Ok(())
    }

    /// Past the progress timeout: names the stopped agents, or else those that did not report.
    fn no_progress(&self, have: &[bool], quiet: Duration, at: &str) -> Stop {
        let stopped: Vec<String> = (0..self.pids.len())
            .filter(|&i| procfs::stat(self.pids[i]).is_some_and(|s| s.is_stopped()))
            .map(|i| format!("agent {} (pid {})", i + 1, self.pids[i]))
            .collect();
        if !stopped.is_empty() {
            return Stop::Failed(format!(
                "no progress for {:.1} s {at}: {} stopped (SIGSTOP or a debugger; alive to iceoryx2 but not running); the run stopped there",
                quiet.as_secs_f64(),
                if stopped.len() == 1 {
                    format!("{} is", stopped[0])
                } else {
                    format!("{} are", stopped.join(", "))
                }
            ));
        }
        let ids: Vec<String> = (0..have.len())
            .filter(|&i| !have[i])
            .map(|i| (i + 1).to_string())
            .collect();
        Stop::Failed(format!(
            "no progress for {:.1} s {at}: agent(s) {} are alive but have not reported (hung?); the run stopped there",
            quiet.as_secs_f64(),
            ids.join(", ")
        ))
    }
}
