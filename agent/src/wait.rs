//! Waiting: every wait of the agent is cut in slices; between slices it checks for signals and
//! for the coordinator's death ([`CoordinatorWatch`]), and it gives up after the stall timeout
//! without progress.

use crate::error::AgentError;
use anyhow::anyhow;
use ptbc_runtime::bootstrap;
use ptbc_runtime::ipc::{
    self, PeerState, RunId, SleepBoard, SpinAdapt, WaitError, WaitStrategy, WakeListener,
};
use ptbc_runtime::{procfs, signals};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Whether the coordinator is still there. Once its process is known (pid and start time, so a
/// reused pid is not mistaken for it), checking is one small read of /proc; before that the
/// run's nodes are listed, which reads every node's files (N agents do this at once).
#[derive(Debug)]
pub struct CoordinatorWatch {
    run: RunId,
    pid: Option<(u32, u64)>,
    seen: bool,
}

/// A process named by pid and start time.
fn identify(pid: u32) -> Option<(u32, u64)> {
    procfs::stat(pid).map(|s| (pid, s.start_time))
}

impl CoordinatorWatch {
    pub fn new(run: RunId, pid: Option<u32>) -> Self {
        let pid = pid.and_then(identify);
        Self {
            run,
            seen: pid.is_some(),
            pid,
        }
    }

    /// The coordinator's pid as the handshake told it, unless its process is known already.
    pub fn learn_pid(&mut self, pid: u32) {
        if self.pid.is_none() {
            self.pid = identify(pid);
        }
    }

    /// `Err(why)` when the coordinator has died or left.
    pub fn check(&mut self) -> Result<(), String> {
        if let Some((pid, started)) = self.pid {
            return match procfs::stat(pid) {
                Some(s) if s.start_time == started && !s.has_ended() => Ok(()),
                _ => Err(format!("its process (pid {pid}) has ended")),
            };
        }
        let nodes = match ipc::list_nodes(self.run) {
            Ok(n) => n,
            Err(e) => {
                tracing::warn!("cannot check the coordinator's liveness: {e}");
                return Ok(());
            }
        };
        let mine: Vec<_> = nodes
            .iter()
            .filter(|n| n.name == ipc::COORDINATOR_NODE)
            .collect();
        if let Some(alive) = mine.iter().find(|n| n.state == PeerState::Alive) {
            self.seen = true;
            self.pid = alive
                .pid
                .and_then(|p| u32::try_from(p).ok())
                .and_then(identify);
            return Ok(());
        }
        match mine.first().map(|n| n.state) {
            // Transient (node being torn down) or not ours to judge: the timeouts still bound
            // the wait.
            Some(PeerState::Inaccessible | PeerState::Undefined) => Ok(()),
            Some(state) => Err(format!("its node is {state:?}")),
            None if self.seen => Err("its node has left".into()),
            None => Ok(()),
        }
    }
}

/// Waits cut in slices, checking between slices for signals and for the coordinator's death,
/// and giving up after `stall` without progress.
#[derive(Debug)]
pub struct Waiting {
    pub listener: WakeListener,
    pub strategy: WaitStrategy,
    pub stall: Duration,
    pub board: Option<Arc<SleepBoard>>,
    /// This agent's slot on the sleep board.
    pub slot: usize,
    pub adapt: SpinAdapt,
    pub coordinator: CoordinatorWatch,
}

impl Waiting {
    /// Waits until `ready` returns `Some`.
    pub fn wait<T>(
        &mut self,
        mut ready: impl FnMut() -> Result<Option<T>, AgentError>,
    ) -> Result<T, AgentError> {
        let start = Instant::now();
        loop {
            if let Some(sig) = signals::received() {
                return Err(AgentError::Interrupted(sig));
            }
            let flag = self.board.as_ref().and_then(|b| b.flag(self.slot));
            match self.strategy.wait_with(
                &self.listener,
                bootstrap::WAIT_SLICE,
                flag,
                &mut self.adapt,
                &mut ready,
            ) {
                Ok(v) => return Ok(v),
                Err(WaitError::Condition(e)) => return Err(e),
                Err(WaitError::Wake(e)) => {
                    return Err(anyhow!(e).context("waiting for a wake-up").into());
                }
                Err(WaitError::Timeout { .. }) => {
                    self.coordinator
                        .check()
                        .map_err(AgentError::CoordinatorGone)?;
                    if start.elapsed() > self.stall {
                        return Err(AgentError::Other(anyhow!(
                            "no progress for {:?} although the coordinator is alive",
                            self.stall
                        )));
                    }
                }
            }
        }
    }

    /// The wait counts so far onto this agent's slot of the sleep board, where the coordinator
    /// reads them for the summary.
    pub fn publish_tally(&self) {
        if let Some(board) = &self.board {
            board.publish_tally(self.slot, &self.adapt.tally());
        }
    }

    /// The wait statistics, for the log.
    pub fn log_stats(&self, agent: u32) {
        let a = &self.adapt;
        tracing::debug!(
            agent,
            spin_hits = a.spin_hits,
            blocked = a.blocked,
            unpolled = a.unpolled,
            disturbed = a.disturbed_waits,
            typical_wait_us = a.typical_wait().as_micros() as u64,
            "waits"
        );
    }
}
