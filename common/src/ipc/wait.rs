//! How a process waits for its data: the one [`WaitStrategy`] interface.
//!
//! All strategies share three rules, because iceoryx2 0.10 was observed to wake up spuriously by
//! the thousand and a WaitSet was seen sleeping through pending events:
//! * the condition is checked first, and again after *every* wake-up or timeout;
//! * blocking happens only on [`WakeListener`] with a bounded slice ([`MAX_BLOCK_SLICE`]), so a
//!   lost notification costs at most one slice, never the whole timeout;
//! * no strategy spins without bound: every one ends up blocking until the deadline.

use std::time::{Duration, Instant};

use std::sync::atomic::AtomicU32;

use super::sleepers::{announce_awake, announce_sleep};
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

/// Adapts the polling phase to how productive it is. On a quiet machine a neighbour answers
/// within the spin budget and polling saves a kernel wake-up per hop; when other work loads the
/// cores (or more processes than cores wait), the peer is not scheduled during the budget, the
/// spin is pure loss, and blocking at once is faster. So: over each window of waits that needed
/// to wait at all, if fewer than a quarter were answered while polling, polling is switched off
/// for the next [`SpinAdapt::OFF_WAITS`] waits, then tried again.
#[derive(Debug, Clone, Default)]
pub struct SpinAdapt {
    window: u32,
    hits: u32,
    off_for: u32,
    /// Waits answered while polling / waits that had to block, since creation.
    pub spin_hits: u64,
    pub blocked: u64,
}

impl SpinAdapt {
    const WINDOW: u32 = 32;
    pub const OFF_WAITS: u32 = 512;

    fn budget(&mut self, configured: Duration) -> Duration {
        if self.off_for > 0 {
            self.off_for -= 1;
            Duration::ZERO
        } else {
            configured
        }
    }

    fn record(&mut self, polled: bool, hit: bool) {
        if hit {
            self.spin_hits += 1;
        } else {
            self.blocked += 1;
        }
        if !polled {
            return;
        }
        self.window += 1;
        self.hits += u32::from(hit);
        if self.window >= Self::WINDOW {
            if self.hits * 4 < self.window {
                self.off_for = Self::OFF_WAITS;
            }
            self.window = 0;
            self.hits = 0;
        }
    }
}

impl WaitStrategy {
    /// [`Self::wait_with`] without a sleep flag and without adaptation.
    pub fn wait<T, E, F>(
        &self,
        listener: &WakeListener,
        timeout: Duration,
        ready: F,
    ) -> Result<T, WaitError<E>>
    where
        E: std::error::Error + 'static,
        F: FnMut() -> Result<Option<T>, E>,
    {
        self.wait_with(listener, timeout, None, &mut SpinAdapt::default(), ready)
    }

    /// Waits until `ready` yields a value or `timeout` passes. `sleep_flag` is this waiter's
    /// slot on the run's [`super::SleepBoard`]: raised just before blocking (and the condition
    /// checked once more), so notifiers can skip the wake-up while it polls. `adapt` carries the
    /// spin statistics across waits (used by [`Self::SpinThenBlock`]).
    pub fn wait_with<T, E, F>(
        &self,
        listener: &WakeListener,
        timeout: Duration,
        sleep_flag: Option<&AtomicU32>,
        adapt: &mut SpinAdapt,
        mut ready: F,
    ) -> Result<T, WaitError<E>>
    where
        E: std::error::Error + 'static,
        F: FnMut() -> Result<Option<T>, E>,
    {
        let start = Instant::now();
        let deadline = start + timeout;

        if let Some(v) = ready().map_err(WaitError::Condition)? {
            return Ok(v);
        }

        let poll_budget = match *self {
            Self::Block => Duration::ZERO,
            Self::SpinThenBlock { spin } => adapt.budget(spin),
            Self::Yield => YIELD_POLL_BUDGET,
        };
        let polled = !poll_budget.is_zero();
        if polled {
            let poll_end = (start + poll_budget).min(deadline);
            while Instant::now() < poll_end {
                std::thread::yield_now();
                if let Some(v) = ready().map_err(WaitError::Condition)? {
                    adapt.record(true, true);
                    return Ok(v);
                }
            }
        }
        adapt.record(polled, false);

        loop {
            let now = Instant::now();
            if now >= deadline {
                return Err(WaitError::Timeout {
                    service: listener.service().to_owned(),
                    waited: now - start,
                    peer_loss_seen: listener.peer_loss_seen(),
                });
            }
            if let Some(flag) = sleep_flag {
                announce_sleep(flag);
                // The Dekker check: data published before the notifier read our flag is seen here.
                match ready() {
                    Ok(None) => {}
                    found => {
                        announce_awake(flag);
                        if let Some(v) = found.map_err(WaitError::Condition)? {
                            return Ok(v);
                        }
                    }
                }
            }
            let blocked = listener.block((deadline - now).min(MAX_BLOCK_SLICE));
            if let Some(flag) = sleep_flag {
                announce_awake(flag);
            }
            blocked?;
            if let Some(v) = ready().map_err(WaitError::Condition)? {
                return Ok(v);
            }
        }
    }
}
