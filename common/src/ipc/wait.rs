//! How a process waits for its data: the one [`WaitStrategy`] interface.
//!
//! All strategies share three rules, because iceoryx2 0.10 was observed to wake up spuriously by
//! the thousand and a WaitSet was seen sleeping through pending events:
//! * the condition is checked first, and again after *every* wake-up or timeout;
//! * blocking happens only on [`WakeListener`] with a bounded slice ([`MAX_BLOCK_SLICE`]), so a
//!   lost notification costs at most one slice, never the whole timeout;
//! * no strategy spins without bound: every one ends up blocking until the deadline.

use std::time::{Duration, Instant};

use super::wake::{WakeError, WakeListener};

/// Spin budget of the default strategy. On two cores a wake-up through the kernel costs
/// 15–70 µs, a yield-poll about 1.5 µs; a peer usually answers within this budget in
/// lock-step, and a longer budget only burns the core the peer needs.
pub const DEFAULT_SPIN: Duration = Duration::from_micros(200);

/// How long [`WaitStrategy::Yield`] polls before it falls back to blocking.
pub const YIELD_POLL_BUDGET: Duration = Duration::from_millis(20);

/// Longest single blocking wait; bounds the cost of a lost wake-up.
pub const MAX_BLOCK_SLICE: Duration = Duration::from_millis(50);

/// How to wait for a condition that a peer makes true and signals on a [`WakeListener`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WaitStrategy {
    /// Block on the listener (with timeout slices), re-checking after each wake-up. Least CPU,
    /// highest latency.
    Block,
    /// Poll the condition with `yield_now` for up to `spin`, then block like [`Self::Block`].
    SpinThenBlock { spin: Duration },
    /// Poll with `yield_now` for up to [`YIELD_POLL_BUDGET`] per wait, then block. Lowest
    /// latency, but keeps a core busy while waiting.
    Yield,
}

impl Default for WaitStrategy {
    fn default() -> Self {
        Self::SpinThenBlock { spin: DEFAULT_SPIN }
    }
}

/// Why a wait ended without the condition becoming true.
#[derive(Debug, thiserror::Error)]
pub enum WaitError<E: std::error::Error + 'static> {
    #[error(
        "timed out after {waited:?} waiting on {service:?}{}",
        if *peer_loss_seen { " (a peer's notifier died or was dropped meanwhile)" } else { "" }
    )]
    Timeout {
        service: String,
        waited: Duration,
        peer_loss_seen: bool,
    },
    #[error(transparent)]
    Condition(E),
    #[error(transparent)]
    Wake(#[from] WakeError),
}

impl WaitStrategy {
    /// Waits until `ready` returns `Ok(Some(v))` and returns `v`.
    ///
    /// `ready` is the "is my data there?" check; it may consume data (e.g. receive samples) and
    /// return `Ok(None)` while it needs more. Its errors end the wait as
    /// [`WaitError::Condition`]; a stop flag set by the process' signal handler is best checked
    /// there. After `timeout` the condition is checked one last time, then
    /// [`WaitError::Timeout`] is returned.
    pub fn wait<T, E, F>(
        &self,
        listener: &WakeListener,
        timeout: Duration,
        mut ready: F,
    ) -> Result<T, WaitError<E>>
    where
        E: std::error::Error + 'static,
        F: FnMut() -> Result<Option<T>, E>,
    {
        let start = Instant::now();
        let deadline = start + timeout;
        let poll_budget = match *self {
            Self::Block => Duration::ZERO,
            Self::SpinThenBlock { spin } => spin,
            Self::Yield => YIELD_POLL_BUDGET,
        };

        if let Some(v) = ready().map_err(WaitError::Condition)? {
            return Ok(v);
        }

        if !poll_budget.is_zero() {
            let poll_end = (start + poll_budget).min(deadline);
            while Instant::now() < poll_end {
                std::thread::yield_now();
                if let Some(v) = ready().map_err(WaitError::Condition)? {
                    return Ok(v);
                }
            }
        }

        loop {
            let now = Instant::now();
            if now >= deadline {
                return Err(WaitError::Timeout {
                    service: listener.service().to_owned(),
                    waited: now - start,
                    peer_loss_seen: listener.peer_loss_seen(),
                });
            }
            listener.block((deadline - now).min(MAX_BLOCK_SLICE))?;
            if let Some(v) = ready().map_err(WaitError::Condition)? {
                return Ok(v);
            }
        }
    }
}
