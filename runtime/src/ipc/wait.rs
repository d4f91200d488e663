//! How a process waits for its data: the one [`WaitStrategy`] interface.
//!
//! All strategies share three rules, because iceoryx2 0.10 was observed to wake up spuriously by
//! the thousand and a WaitSet was seen sleeping through pending events:
//! * the condition is checked first, and again after *every* wake-up or timeout;
//! * blocking happens only with a bounded slice ([`MAX_BLOCK_SLICE`]), on the waiter's sleep
//!   flag when it has one (a futex, see [`super::SleepBoard`]), else on its [`WakeListener`], so
//!   a lost notification costs at most one slice, never the whole timeout;
//! * no strategy spins without bound: every one ends up blocking until the deadline.

use std::time::{Duration, Instant};

use ptbc_numerics::results::WaitTally;
use std::sync::atomic::AtomicU32;

use super::regime::{Regime, RegimeCell};
use super::sleepers::{Slept, announce_awake, announce_sleep, sleep_on};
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
    /// Poll with `yield_now` for up to [`YIELD_POLL_BUDGET`] per wait, then block (also after a
    /// single yield longer than the long-yield bound, see [`SpinAdapt`]). Lowest latency on a
    /// quiet machine, but keeps a core busy while waiting and collapses beside CPU hogs.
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

/// A single `yield_now` that takes longer than this means the core went to a process that does
/// not give it back (a CPU hog, a build) for a scheduler slice (measured here: 1–6 ms with two
/// busy loops on two cores). Cooperating ptbc processes each hand the core on after a poll or
/// a stage (up to ~50 µs at N = 100, with publishes and the coordinator's row writing), so the
/// bound grows with how many share a core ([`SpinAdapt::for_processes`]).
pub const LONG_YIELD: Duration = Duration::from_millis(1);

/// Upper bound of one cooperating process' turn on a core, for [`SpinAdapt::for_processes`].
const TURN: Duration = Duration::from_micros(50);

/// Adapts the polling phase of [`WaitStrategy::SpinThenBlock`] to what it buys.
///
/// * **Regime.** Whether to poll at all is the run's choice, not the waiter's: with a
///   [`RegimeCell`] attached, a wait in the blocking regime blocks at once (see
///   [`super::RegimeChooser`] for why one waiter deciding alone made the regime a matter of chance).
/// * **Budget.** Polling pays off when the data comes while polling; how long that takes grows
///   with the number of processes sharing the cores (at N = 50 on two cores a round takes
///   ~150 µs when everyone polls). So the budget follows the typical wait (an average over
///   recent waits that had to wait): four times it, at least the configured spin, at most
///   [`SpinAdapt::CAP_FACTOR`] times it. When the typical wait is longer than that cap (a slow
///   agent, a paced clock) the budget drops back to the configured spin, so idle waiting
///   costs little CPU.
/// * **Long yields.** A yield longer than the long-yield bound handed the core to a process
///   that kept it: that one wait blocks at once, so the peers get the core back.
#[derive(Debug, Clone)]
pub struct SpinAdapt {
    /// A yield longer than this counts as disturbed.
    long_yield: Duration,
    regime: Option<RegimeCell>,
    /// The last wait ended in a timeout.
    timed_out: bool,
    /// Average time until the data came, over waits that had to wait (exponential, 1/16);
    /// `None` until the first budget is asked for.
    typical: Option<Duration>,
    /// Largest budget, as of the last [`Self::budget`].
    cap: Duration,
    /// Waits answered while polling / waits that had to block, since creation.
    pub spin_hits: u64,
    pub blocked: u64,
    /// Of `blocked`: those that did not poll first.
    pub unpolled: u64,
    /// Polled waits that saw a long yield.
    pub disturbed_waits: u64,
}

impl Default for SpinAdapt {
    fn default() -> Self {
        Self::for_processes(1)
    }
}

impl SpinAdapt {
    /// For a waiter among `processes` cooperating processes (a run's agents and coordinator)
    /// on this machine's cores.
    pub fn for_processes(processes: usize) -> Self {
        let cores = std::thread::available_parallelism().map_or(1, |c| c.get());
        let per_core = u32::try_from(processes.div_ceil(cores)).unwrap_or(u32::MAX);
        Self {
            long_yield: LONG_YIELD.max(TURN.saturating_mul(per_core)),
            regime: None,
            timed_out: false,
            typical: None,
            cap: Duration::ZERO,
            spin_hits: 0,
            blocked: 0,
            unpolled: 0,
            disturbed_waits: 0,
        }
    }

    /// Follows the run's regime: no polling while it says [`Regime::Block`].
    pub fn with_regime(mut self, regime: Option<RegimeCell>) -> Self {
        self.regime = regime;
        self
    }

    /// Largest budget, in multiples of the configured spin.
    pub const CAP_FACTOR: u32 = 16;

    /// The poll budget of the next wait.
    pub fn budget(&mut self, configured: Duration) -> Duration {
        // A wait that goes on after a timed-out slice (a stopped peer, a long pause) has
        // polled already: polling again every slice would cost CPU for nothing.
        if self.timed_out {
            return Duration::ZERO;
        }
        if self
            .regime
            .as_ref()
            .is_some_and(|r| r.get() == Regime::Block)
        {
            return Duration::ZERO;
        }
        let cap = configured * Self::CAP_FACTOR;
        self.cap = cap;
        // Optimistic start (the full budget): starting low would see the slow, mostly
        // blocking regime of a large N.
        let typical = *self.typical.get_or_insert(cap / 4);
        if typical > cap {
            configured
        } else {
            (typical * 4).clamp(configured, cap)
        }
    }

    /// One wait that had to wait: `polled` whether it polled at all, `hit` whether the data came
    /// while polling, `waited` how long until the data came (or the wait gave up), `disturbed`
    /// whether a yield took longer than the long-yield bound.
    fn record(&mut self, polled: bool, hit: bool, waited: Duration, disturbed: bool) {
        if hit {
            self.spin_hits += 1;
        } else {
            self.blocked += 1;
        }
        self.unpolled += u64::from(!polled);
        self.disturbed_waits += u64::from(disturbed);
        // Exponential average; one long wait (the start barrier, a stall) counts as twice the
        // cap, so only lasting long waits push the budget back to the configured spin.
        if let Some(typical) = self.typical.as_mut() {
            let waited = waited.min(self.cap * 2);
            *typical = if waited > *typical {
                *typical + (waited - *typical) / 16
            } else {
                *typical - (*typical - waited) / 16
            };
        }
    }

    /// The counts so far, as the summary reports them.
    pub fn tally(&self) -> WaitTally {
        WaitTally {
            polled_hits: self.spin_hits,
            polled_then_blocked: self.blocked - self.unpolled,
            blocked_unpolled: self.unpolled,
            long_yields: self.disturbed_waits,
        }
    }

    /// The current average wait (see the type's docs).
    pub fn typical_wait(&self) -> Duration {
        self.typical.unwrap_or_default()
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
            adapt.timed_out = false;
            return Ok(v);
        }

        let poll_budget = match *self {
            Self::Block => Duration::ZERO,
            Self::SpinThenBlock { spin } => adapt.budget(spin),
            Self::Yield => YIELD_POLL_BUDGET,
        };
        let polled = !poll_budget.is_zero();
        let mut disturbed = false;
        if polled {
            let poll_end = (start + poll_budget).min(deadline);
            let mut last = start;
            loop {
                std::thread::yield_now();
                let now = Instant::now();
                disturbed = now - last > adapt.long_yield;
                last = now;
                if let Some(v) = ready().map_err(WaitError::Condition)? {
                    adapt.record(true, true, now - start, disturbed);
                    adapt.timed_out = false;
                    return Ok(v);
                }
                // After a long yield the cores are contended: blocking lets the peers run.
                if disturbed || now >= poll_end {
                    break;
                }
            }
        }
        let result = Self::block_until(listener, start, deadline, sleep_flag, &mut ready);
        adapt.record(polled, false, start.elapsed(), disturbed);
        adapt.timed_out = matches!(result, Err(WaitError::Timeout { .. }));
        result
    }

    fn block_until<T, E, F>(
        listener: &WakeListener,
        start: Instant,
        deadline: Instant,
        sleep_flag: Option<&AtomicU32>,
        ready: &mut F,
    ) -> Result<T, WaitError<E>>
    where
        E: std::error::Error + 'static,
        F: FnMut() -> Result<Option<T>, E>,
    {
        loop {
            let now = Instant::now();
            if now >= deadline {
                return Err(WaitError::Timeout {
                    service: listener.service().to_owned(),
                    waited: now - start,
                    peer_loss_seen: listener.peer_loss_seen(),
                });
            }
            let slice = (deadline - now).min(MAX_BLOCK_SLICE);
            match sleep_flag {
                Some(flag) => {
                    announce_sleep(flag);
                    // The Dekker check: data published before the notifier read our flag is
                    // seen here.
                    match ready() {
                        Ok(None) => {}
                        found => {
                            announce_awake(flag);
                            if let Some(v) = found.map_err(WaitError::Condition)? {
                                return Ok(v);
                            }
                        }
                    }
                    let slept = sleep_on(flag, slice);
                    announce_awake(flag);
                    match slept {
                        Slept::Woken => {}
                        // Notifiers without the board (outside tools) and iceoryx2's own
                        // events (a peer's notifier dead or dropped) reach the listener only:
                        // taken after every slice that passed without a wake-up.
                        Slept::TimedOut => listener.drain()?,
                        Slept::Unsupported => listener.block(slice)?,
                    }
                }
                None => listener.block(slice)?,
            }
            if let Some(v) = ready().map_err(WaitError::Condition)? {
                return Ok(v);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const SPIN: Duration = Duration::from_micros(200);
    const US: Duration = Duration::from_micros(1);

    #[test]
    fn budget_starts_full_and_follows_the_typical_wait() {
        let mut a = SpinAdapt::for_processes(11);
        let cap = SPIN * SpinAdapt::CAP_FACTOR;
        assert_eq!(a.budget(SPIN), cap, "optimistic start");
        for _ in 0..200 {
            a.budget(SPIN);
            a.record(true, true, 100 * US, false);
        }
        let b = a.budget(SPIN);
        assert!(b >= 4 * 100 * US && b <= 4 * 110 * US, "4 × typical: {b:?}");
        for _ in 0..200 {
            a.budget(SPIN);
            a.record(true, true, 10 * US, false);
        }
        assert_eq!(a.budget(SPIN), SPIN, "never below the configured spin");
        // A slow peer: waits far beyond the cap bring the budget back to the configured spin
        // (answered while polling here, so that the hit-rate fallback stays out of it).
        for _ in 0..200 {
            a.budget(SPIN);
            a.record(true, true, Duration::from_secs(1), false);
        }
        assert!(a.typical_wait() > cap);
        assert_eq!(a.budget(SPIN), SPIN);
    }

    #[test]
    fn the_blocking_regime_switches_polling_off_for_every_waiter() {
        let run = super::super::RunId::random();
        let board = std::sync::Arc::new(super::super::SleepBoard::create(run, 3).unwrap());
        let cell = RegimeCell::new(board.clone(), 2).unwrap();
        let mut a = SpinAdapt::for_processes(3).with_regime(RegimeCell::new(board.clone(), 2));
        let mut b = SpinAdapt::for_processes(3).with_regime(RegimeCell::new(board, 2));
        assert!(!a.budget(SPIN).is_zero(), "a new board polls");
        cell.set(Regime::Block);
        assert!(a.budget(SPIN).is_zero() && b.budget(SPIN).is_zero());
        a.record(false, false, 50 * US, false);
        assert_eq!(a.tally().blocked_unpolled, 1);
        cell.set(Regime::Poll);
        assert!(!a.budget(SPIN).is_zero() && !b.budget(SPIN).is_zero());
        assert!(
            RegimeCell::new(
                std::sync::Arc::new(
                    super::super::SleepBoard::create(super::super::RunId::random(), 1).unwrap()
                ),
                1
            )
            .is_none()
        );
    }

    #[test]
    fn long_yields_are_counted_but_do_not_switch_polling_off() {
        let mut a = SpinAdapt::for_processes(3);
        for _ in 0..1000 {
            assert!(!a.budget(SPIN).is_zero());
            a.record(true, false, 5 * SPIN, true);
        }
        let t = a.tally();
        assert_eq!(
            (t.polled_then_blocked, t.long_yields, t.polled_hits),
            (1000, 1000, 0)
        );
    }

    #[test]
    fn a_wait_continued_after_a_timeout_does_not_poll_again() {
        let mut a = SpinAdapt::for_processes(3);
        assert!(!a.budget(SPIN).is_zero());
        a.timed_out = true;
        assert!(a.budget(SPIN).is_zero());
        a.timed_out = false;
        assert!(!a.budget(SPIN).is_zero());
    }

    #[test]
    fn long_yield_bound_grows_with_processes_per_core() {
        let cores = std::thread::available_parallelism().map_or(1, |c| c.get());
        assert_eq!(SpinAdapt::for_processes(1).long_yield, LONG_YIELD);
        let big = SpinAdapt::for_processes(200 * cores);
        assert_eq!(big.long_yield, TURN * 200);
    }
}
