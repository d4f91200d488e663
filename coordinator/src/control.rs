//! The `control` stream as the coordinator reads it: which messages are an agent's, which are
//! forged, and stop requests from outside.
//!
//! Any process of the user can publish on `control` (outside tools have spare slots there).
//! A `Ready` or an `Abort` counts only when it comes from the publisher the agent it names
//! reported in its hello ([`ControlReader::admit`], checked by [`ControlSubscriber`]):
//! anything else is forged, logged in one warn line naming the agent and pid it claims, and
//! ignored. A `Stop` is for outside tools and is taken from anyone; its sender's pid is only a
//! claim, and the run's reason says so ([`stop_reason`]).

use crate::peer_watch::Failing;
use ptbc_runtime::ipc::{Admitted, ControlKind, ControlSubscriber, StreamError};

/// Forged messages logged one by one; after that, one line says the rest go unlogged.
const FORGED_LOGGED: u64 = 20;

/// A control message that matters to the run.
#[derive(Debug, Clone, Copy)]
pub enum Control {
    /// The agent (0-based id) has created its ports.
    Ready(u32),
    /// An agent gives up.
    Abort(Failing),
    /// Somebody asks for a stop; `pid` is what the message claims.
    Stop { pid: u32 },
}

#[derive(Debug)]
pub struct ControlReader {
    sub: ControlSubscriber,
    n_agents: usize,
    forged: u64,
}

impl ControlReader {
    pub fn new(sub: ControlSubscriber, n_agents: usize) -> Self {
        Self {
            sub,
            n_agents,
            forged: 0,
        }
    }

    /// `a`'s `Ready` and `Abort` come from the control publisher of its hello.
    pub fn admit(&mut self, a: &Admitted) {
        self.sub.admit(a.agent, a.control_publisher);
    }

    /// The next message that counts; forged and unknown ones are passed over.
    pub fn try_next(&mut self) -> Result<Option<Control>, StreamError> {
        while let Some(m) = self.sub.try_next()? {
            let msg = m.msg;
            let kind = match m.kind {
                Ok(kind) => kind,
                Err(raw) => {
                    tracing::debug!(kind = raw, pid = msg.pid, "control message of unknown kind");
                    continue;
                }
            };
            match kind {
                ControlKind::Stop => return Ok(Some(Control::Stop { pid: msg.pid })),
                _ if !m.verified => self.forged(kind, msg.agent, msg.pid),
                ControlKind::Ready => return Ok(Some(Control::Ready(msg.agent))),
                ControlKind::Abort => {
                    return Ok(Some(Control::Abort(Failing {
                        agent: msg.agent,
                        pid: msg.pid,
                        code: msg.code,
                        step: msg.step,
                    })));
                }
            }
        }
        Ok(None)
    }

    fn forged(&mut self, kind: ControlKind, agent: u32, pid: u32) {
        self.forged += 1;
        let what = match kind {
            ControlKind::Ready => "ready",
            _ => "abort",
        };
        let claimed = if (agent as usize) < self.n_agents {
            format!("agent {}", u64::from(agent) + 1)
        } else {
            format!("agent id {agent} (not of this run)")
        };
        if self.forged <= FORGED_LOGGED {
            tracing::warn!(
                "ignored a forged {what} on `control`: it claims to be from {claimed}, pid {pid}, \
                 but does not come from that agent's own publisher"
            );
        }
        if self.forged == FORGED_LOGGED {
            tracing::warn!("further forged control messages are ignored without a word");
        }
    }
}

/// The reason a run stopped on request records: who asked, as far as anyone can tell.
pub fn stop_reason(pid: u32, when: &str) -> String {
    format!(
        "stop requested by an outside process (pid claimed {pid}, unverified) {when}; the run \
         stopped there"
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_stop_reason_says_the_pid_is_a_claim() {
        assert_eq!(
            stop_reason(42, "at step 3 (t = 0.5)"),
            "stop requested by an outside process (pid claimed 42, unverified) at step 3 \
             (t = 0.5); the run stopped there"
        );
    }
}
