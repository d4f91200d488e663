//! The wait regime of a run: whether the lock-step polls or blocks, chosen once for every
//! waiter by the coordinator from the throughput it measures, and published in its slot of the
//! sleep board ([`RegimeCell`]); each `spin-block` wait reads it before it polls.
//!
//! Why one regime for all: a lock-step of more processes than cores is fast only when
//! (nearly) all of them poll — a poller whose neighbours block waits for their kernel
//! wake-ups anyway — and slow, but the better choice beside CPU hogs, when all block. Each
//! waiter deciding alone from what it saw (long yields, hit rates) made both states stable:
//! a few waiters that stopped polling at the start slowed everyone's waits, which then looked
//! like contention to the others, and which regime a run ended in was chance (N = 50:
//! 1 400 or 5 500 rounds/s, back to back). The coordinator instead compares the two directly:
//! it measures the regime in use over a hold period, tries the other for a short probe, and
//! keeps the faster; a probe that loses doubles the next hold, so a settled run spends little
//! time in the worse regime, and a change of load is still noticed within [`MAX_HOLD`].

use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use super::sleepers::{Counter, SleepBoard};

/// How the `spin-block` waiters of a run wait.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Regime {
    /// Poll (yielding) for the adaptive budget, then block.
    Poll = 0,
    /// Block at once.
    Block = 1,
}

impl Regime {
    fn other(self) -> Self {
        match self {
            Self::Poll => Self::Block,
            Self::Block => Self::Poll,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Poll => "poll",
            Self::Block => "block",
        }
    }
}

/// The regime word in the coordinator's slot of the sleep board (0, the board's initial value,
/// is [`Regime::Poll`]).
#[derive(Clone)]
pub struct RegimeCell {
    board: Arc<SleepBoard>,
    slot: usize,
}

impl std::fmt::Debug for RegimeCell {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "RegimeCell(slot {}, {:?})", self.slot, self.get())
    }
}

impl RegimeCell {
    /// The cell of slot `slot` (the coordinator's, N); `None` if the board has no such slot.
    pub fn new(board: Arc<SleepBoard>, slot: usize) -> Option<Self> {
        board.counter(slot, Counter::Regime)?;
        Some(Self { board, slot })
    }

    /// The regime in force. Relaxed: a waiter that sees a change one wait late loses nothing.
    #[inline]
    pub fn get(&self) -> Regime {
        match self
            .board
            .counter(self.slot, Counter::Regime)
            .map_or(0, |c| c.load(Ordering::Relaxed))
        {
            1 => Regime::Block,
            _ => Regime::Poll,
        }
    }

    /// The coordinator: every waiter waits in `regime` from its next wait on.
    pub fn set(&self, regime: Regime) {
        if let Some(c) = self.board.counter(self.slot, Counter::Regime) {
            c.store(regime as u64, Ordering::Relaxed);
        }
    }
}

/// Measurement of a regime starts this long after switching to it: waiters still in a wait of
/// the old regime finish it first.
pub const SETTLE: Duration = Duration::from_millis(10);
/// How long the regime not in use is tried.
pub const PROBE: Duration = Duration::from_millis(50);
/// First hold of the regime that won a probe; doubled after every probe it wins again.
pub const BASE_HOLD: Duration = Duration::from_secs(1);
/// Longest hold: a change of load is noticed within about this long.
pub const MAX_HOLD: Duration = Duration::from_secs(8);
/// A probe must beat the regime in use by this fraction to replace it (noise must not flip
/// the regime back and forth).
pub const MARGIN: f64 = 0.05;

/// What the chooser is doing.
#[derive(Debug, Clone, Copy)]
enum Phase {
    /// Measuring the current regime from `t0` (rounds `r0`) for `len`; against `incumbent`'s
    /// rate when this is a probe.
    Measure {
        t0: Instant,
        r0: u64,
        len: Duration,
        incumbent: Option<(Regime, f64)>,
    },
    /// Switched at `since`; measuring starts after [`SETTLE`].
    Settle {
        since: Instant,
        len: Duration,
        incumbent: Option<(Regime, f64)>,
    },
}

/// The coordinator's choice of the regime (see the module docs), fed with the exchange rounds
/// done so far.
#[derive(Debug, Clone)]
pub struct RegimeChooser {
    current: Regime,
    phase: Phase,
    hold: Duration,
    last: Instant,
    /// Time spent in each regime ([`Regime::Poll`], [`Regime::Block`]).
    pub time_in: [Duration; 2],
    /// Times the regime changed (probes included).
    pub switches: u64,
}

impl RegimeChooser {
    /// Starts in [`Regime::Poll`] (the faster one on a quiet machine), measuring it first.
    pub fn new(now: Instant) -> Self {
        Self {
            current: Regime::Poll,
            phase: Phase::Settle {
                since: now,
                len: PROBE,
                incumbent: None,
            },
            hold: BASE_HOLD,
            last: now,
            time_in: [Duration::ZERO; 2],
            switches: 0,
        }
    }

    pub fn current(&self) -> Regime {
        self.current
    }

    /// `rounds` exchange rounds are done at `now`; returns the new regime when it changes.
    pub fn update(&mut self, now: Instant, rounds: u64) -> Option<Regime> {
        self.time_in[self.current as usize] += now.saturating_duration_since(self.last);
        self.last = now;
        match self.phase {
            Phase::Settle {
                since,
                len,
                incumbent,
            } => {
                if now.saturating_duration_since(since) >= SETTLE {
                    self.phase = Phase::Measure {
                        t0: now,
                        r0: rounds,
                        len,
                        incumbent,
                    };
                }
                None
            }
            Phase::Measure {
                t0,
                r0,
                len,
                incumbent,
            } => {
                let dt = now.saturating_duration_since(t0);
                if dt < len {
                    return None;
                }
                let rate = rounds.saturating_sub(r0) as f64 / dt.as_secs_f64();
                let (next, len, incumbent) = match incumbent {
                    // The regime in use measured: try the other.
                    None => (self.current.other(), PROBE, Some((self.current, rate))),
                    Some((held, held_rate)) => {
                        let winner = if rate > held_rate * (1.0 + MARGIN) {
                            self.hold = BASE_HOLD;
                            self.current
                        } else {
                            self.hold = (self.hold * 2).min(MAX_HOLD);
                            held
                        };
                        (winner, self.hold, None)
                    }
                };
                self.phase = Phase::Settle {
                    since: now,
                    len,
                    incumbent,
                };
                if next == self.current {
                    // Settling is only needed after a switch.
                    self.phase = Phase::Measure {
                        t0: now,
                        r0: rounds,
                        len,
                        incumbent,
                    };
                    return None;
                }
                self.current = next;
                self.switches += 1;
                Some(next)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Simulated time and rounds.
    struct Sim {
        t: Instant,
        rounds: f64,
    }

    impl Sim {
        fn new() -> Self {
            Self {
                t: Instant::now(),
                rounds: 0.0,
            }
        }

        /// Drives `c` over `secs` in 1 ms ticks with `rate(regime)` rounds per second.
        fn drive(&mut self, c: &mut RegimeChooser, secs: f64, rate: impl Fn(Regime) -> f64) {
            for _ in 0..(secs * 1000.0) as u64 {
                self.rounds += rate(c.current()) / 1000.0;
                self.t += Duration::from_millis(1);
                c.update(self.t, self.rounds as u64);
            }
        }
    }

    #[test]
    fn the_faster_regime_wins_and_probes_get_rarer() {
        for (poll, block, winner) in [
            (6000.0, 1500.0, Regime::Poll),
            (700.0, 5000.0, Regime::Block),
        ] {
            let mut sim = Sim::new();
            let mut c = RegimeChooser::new(sim.t);
            sim.drive(
                &mut c,
                20.0,
                |r| if r == Regime::Poll { poll } else { block },
            );
            assert_eq!(c.current(), winner);
            let loser = winner.other() as usize;
            let share = c.time_in[loser].as_secs_f64() / 20.0;
            // Probes of 50 ms (+ 10 ms settling) after holds of 1, 2, 4, 8, 8 s.
            assert!(
                share < 0.03,
                "{winner:?}: {share} of the time in the slower regime"
            );
            assert!(c.switches <= 12, "{} switches", c.switches);
        }
    }

    #[test]
    fn a_change_of_load_is_followed_within_the_longest_hold() {
        let mut sim = Sim::new();
        let mut c = RegimeChooser::new(sim.t);
        sim.drive(&mut c, 20.0, |r| {
            if r == Regime::Poll { 6000.0 } else { 1500.0 }
        });
        assert_eq!(c.current(), Regime::Poll);
        // Busy loops start: polling collapses.
        sim.drive(&mut c, MAX_HOLD.as_secs_f64() + 1.0, |r| {
            if r == Regime::Poll { 700.0 } else { 5000.0 }
        });
        assert_eq!(c.current(), Regime::Block);
    }

    #[test]
    fn equal_rates_keep_the_regime_in_use() {
        let mut sim = Sim::new();
        let mut c = RegimeChooser::new(sim.t);
        // A stalled run (a stopped agent, a paced clock) measures the same in both.
        sim.drive(&mut c, 10.0, |_| 0.0);
        assert_eq!(c.current(), Regime::Poll);
        assert!(c.time_in[Regime::Block as usize] < Duration::from_millis(300));
    }
}
