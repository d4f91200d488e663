//! Why a run stopped before its end, and how its messages name an agent.

/// Why the run stopped before its end.
#[derive(Debug, thiserror::Error)]
pub enum Stop {
    #[error("interrupted by signal {0}")]
    Interrupted(i32),
    /// Stopped on a `Stop` request on `control` (the reason, see `control::stop_reason`).
    #[error("{0}")]
    Requested(String),
    #[error("{0}")]
    Failed(String),
}

impl From<anyhow::Error> for Stop {
    fn from(e: anyhow::Error) -> Self {
        Stop::Failed(format!("{e:#}"))
    }
}

/// `Err` once a signal has arrived.
pub fn check_signal() -> Result<(), Stop> {
    match ptbc_runtime::signals::received() {
        Some(sig) => Err(Stop::Interrupted(sig)),
        None => Ok(()),
    }
}

/// A person's name for an agent id someone else sent: agent ids on the wire are 0-based and
/// may be anything.
pub fn agent_label(agent: u32, n: usize, pid: u32) -> String {
    if (agent as usize) < n {
        format!("agent {}", agent as u64 + 1)
    } else {
        format!("process {pid} (claiming agent id {agent}, not of this run)")
    }
}
