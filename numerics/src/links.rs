//! The link model of docs/model.md §10–§11, the one implementation that the agent process and the
//! in-process simulation share: sampling, delay and loss of x̂ on every directed link j → i
//! (j sends, i receives), the held values x̄_ij(t) a receiver uses in u_i, the activity a_ij(t)
//! of switching edges, the instants the clock has to land on, the topology epochs and the per-link
//! sample counts.
//!
//! Everything here is a pure function of plain settings (no scenario types, no I/O) and is
//! computed from indices, never by accumulation: sample k of a sender with period Ts is taken at
//! t0 + k·Ts, and "is t a sampling instant" is answered from k = round((t − t0)/Ts) and an exact
//! comparison. Loss decisions come from a counter-based hash of (seed, i, j, k), so every process
//! and every run mode draws the same ones without talking to each other.
//!
//! Agent indices are 0-based in this API, as everywhere in the crate; the hash and every message
//! use the 1-based ids of the files.

use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use thiserror::Error;

// ---------------------------------------------------------------------------------------------
// Loss decisions
// ---------------------------------------------------------------------------------------------

/// SplitMix64's increment, the golden ratio in 64-bit fixed point.
pub const GAMMA: u64 = 0x9E37_79B9_7F4A_7C15;

/// SplitMix64's output function (Stafford's "Mix13"): a bijection of u64 in which every input
/// bit flips every output bit with probability about 1/2.
pub const fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The hash of docs/model.md §10.4 for sample `k` on the link from `sender_id` to `receiver_id`
/// (1-based ids as in the files): h = mix(seed + γ), then h = mix((h ⊕ v) + γ) for v = i, j, k.
/// The first value is SplitMix64's first output for `seed`.
pub const fn loss_hash(seed: u64, receiver_id: u64, sender_id: u64, k: u64) -> u64 {
    let mut h = mix64(seed.wrapping_add(GAMMA));
    h = mix64((h ^ receiver_id).wrapping_add(GAMMA));
    h = mix64((h ^ sender_id).wrapping_add(GAMMA));
    mix64((h ^ k).wrapping_add(GAMMA))
}

/// The uniform number in [0, 1) of the loss decision: the hash's top 53 bits times 2⁻⁵³.
pub fn loss_uniform(seed: u64, receiver_id: u64, sender_id: u64, k: u64) -> f64 {
    (loss_hash(seed, receiver_id, sender_id, k) >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// Is sample `k` from `sender_id` to `receiver_id` (1-based) dropped at loss probability `loss`?
/// Dropped iff u < loss, so loss 0 never drops.
pub fn dropped(seed: u64, receiver_id: u64, sender_id: u64, k: u64, loss: f64) -> bool {
    loss > 0.0 && loss_uniform(seed, receiver_id, sender_id, k) < loss
}

// ---------------------------------------------------------------------------------------------
// Instants
// ---------------------------------------------------------------------------------------------

/// The interval (T⁻, t0 + T) that the prescribed-time clock carries the state across without
/// integrating it (docs/model.md §8). Link instants inside it take effect at t0 + T.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Skipped {
    /// T⁻, the last grid point before the jump.
    pub t_minus: f64,
    /// t0 + T, where the state lands.
    pub t_star: f64,
}

impl Skipped {
    /// T⁻ = t0 + T·(1 − e^{−τ_max}) and t0 + T, evaluated exactly as the clock does.
    pub fn prescribed(t0: f64, t_prescribed: f64, tau_max: f64) -> Self {
        Self {
            t_minus: t0 + t_prescribed * (1.0 - (-tau_max).exp()),
            t_star: t0 + t_prescribed,
        }
    }
}

/// The run's time frame as the link model needs it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LinkTiming {
    /// Start of the run.
    pub t0: f64,
    /// End of the run.
    pub t_end: f64,
    /// `None` for the asymptotic protocol and for runs that end before T⁻.
    pub skipped: Option<Skipped>,
}

impl LinkTiming {
    /// An instant as the clock sees it: inside (T⁻, t0 + T) it moves to t0 + T.
    pub fn effective(&self, t: f64) -> f64 {
        match self.skipped {
            Some(s) if t > s.t_minus && t < s.t_star => s.t_star,
            _ => t,
        }
    }

    /// t0 + k·Ts: one multiplication and one addition, never a sum of steps.
    pub fn nominal_sample_time(&self, period: f64, k: u64) -> f64 {
        self.t0 + k as f64 * period
    }

    /// The grid instant at which sample k of a sender with this period is taken.
    pub fn sample_instant(&self, period: f64, k: u64) -> f64 {
        self.effective(self.nominal_sample_time(period, k))
    }

    /// The grid instant at which sample k reaches a receiver `delay` later: the delay is added to
    /// the nominal sampling time, then the result is made effective.
    pub fn arrival_instant(&self, period: f64, delay: f64, k: u64) -> f64 {
        self.effective(self.nominal_sample_time(period, k) + delay)
    }

    /// Number of samples with sampling instant ≤ min(t, t_end); 0 for a continuous sender.
    pub fn samples_by(&self, period: f64, t: f64) -> u64 {
        if !is_sampling(period) {
            return 0;
        }
        let t = t.min(self.t_end);
        let guess = (t - self.t0) / period;
        last_at_or_before(|k| self.sample_instant(period, k), guess, t).map_or(0, |k| k + 1)
    }

    /// Number of samples a sender with this period takes in the whole run.
    pub fn sample_count(&self, period: f64) -> u64 {
        self.samples_by(period, self.t_end)
    }

    /// The index of the sample taken exactly at grid time `t`, if `t` is a sampling instant.
    pub fn sample_at(&self, period: f64, t: f64) -> Option<u64> {
        if t > self.t_end {
            return None;
        }
        let k = self.samples_by(period, t).checked_sub(1)?;
        (self.sample_instant(period, k) == t).then_some(k)
    }

    /// The last sample that has arrived by grid time `t` (arrival instant ≤ t), if any.
    pub fn latest_arrival(&self, period: f64, delay: f64, t: f64) -> Option<u64> {
        if !is_sampling(period) {
            return None;
        }
        let t = t.min(self.t_end);
        let guess = (t - delay - self.t0) / period;
        last_at_or_before(|k| self.arrival_instant(period, delay, k), guess, t)
    }

    /// The smallest sample period accepted: four times the skipped interval (so no two samples of
    /// one sender land on t0 + T together) and 10⁻¹² of the run's time scale (so consecutive
    /// sampling instants are thousands of ulps apart).
    pub fn min_sample_period(&self) -> f64 {
        let scale = 1e-12 * self.t0.abs().max(self.t_end.abs()).max(1.0);
        let gap = self
            .skipped
            .map_or(0.0, |s| 4.0 * (s.t_star - s.t_minus).max(0.0));
        scale.max(gap)
    }
}

/// A sample period that samples: > 0 (and not NaN).
fn is_sampling(period: f64) -> bool {
    period > 0.0
}

/// The largest k with f(k) ≤ t for a non-decreasing, unbounded f, searched from an estimate.
fn last_at_or_before(f: impl Fn(u64) -> f64, guess: f64, t: f64) -> Option<u64> {
    // A NaN or negative estimate saturates to 0; the estimate is within a step or two.
    let mut k = guess.floor().max(0.0) as u64;
    if f(k) <= t {
        while k < u64::MAX && f(k + 1) <= t {
            k += 1;
        }
        Some(k)
    } else {
        while k > 0 {
            k -= 1;
            if f(k) <= t {
                return Some(k);
            }
        }
        None
    }
}

// ---------------------------------------------------------------------------------------------
// Switching edges
// ---------------------------------------------------------------------------------------------

#[derive(Debug, Error, Clone, PartialEq)]
/// Why a list of `active` intervals is not usable.
pub enum IntervalError {
    #[error(
        "needs at least one [start, end] interval (leave `active` out for an edge that is always there)"
    )]
    /// No interval.
    Empty,
    #[error("interval {index}: {value} is not a finite time (only an end may be inf)")]
    /// A bound is NaN or infinite (only an end may be inf).
    NotFinite {
        /// Position of the interval, from 0.
        index: usize,
        /// The value given.
        value: f64,
    },
    #[error("interval {index}: [{start}, {end}] does not have start < end")]
    /// An interval whose start is not below its end.
    Reversed {
        /// Position of the interval, from 0.
        index: usize,
        /// Its start.
        start: f64,
        /// Its end.
        end: f64,
    },
    #[error(
        "interval {index} starts at {start}, not after the previous one's end {previous_end}: \
         intervals must be in increasing order and must not overlap or touch (write touching \
         intervals as one)"
    )]
    /// An interval that starts at or before the previous one's end.
    Overlapping {
        /// Position of the interval, from 0.
        index: usize,
        /// Its start.
        start: f64,
        /// The previous interval's end.
        previous_end: f64,
    },
}

/// When an edge exists: the union of half-open intervals [a, b), in increasing order, pairwise
/// separated (b_k < a_{k+1}). An edge without them is always active.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "Vec<[f64; 2]>", into = "Vec<[f64; 2]>")]
pub struct ActiveIntervals(Vec<[f64; 2]>);

impl ActiveIntervals {
    /// Intervals are numbered from 1 in errors, as in the file's list.
    pub fn new(intervals: Vec<[f64; 2]>) -> Result<Self, IntervalError> {
        if intervals.is_empty() {
            return Err(IntervalError::Empty);
        }
        let mut previous_end = f64::NEG_INFINITY;
        for (k, &[start, end]) in intervals.iter().enumerate() {
            let index = k + 1;
            if !start.is_finite() {
                return Err(IntervalError::NotFinite {
                    index,
                    value: start,
                });
            }
            if end.is_nan() || end == f64::NEG_INFINITY {
                return Err(IntervalError::NotFinite { index, value: end });
            }
            // Neither is NaN here.
            if start >= end {
                return Err(IntervalError::Reversed { index, start, end });
            }
            if start <= previous_end {
                return Err(IntervalError::Overlapping {
                    index,
                    start,
                    previous_end,
                });
            }
            previous_end = end;
        }
        Ok(Self(intervals))
    }

    /// The intervals [a, b), in increasing order.
    pub fn intervals(&self) -> &[[f64; 2]] {
        &self.0
    }

    /// a_ij(t) ≠ 0: some interval has effective a ≤ t < effective b (right-continuous).
    pub fn is_active(&self, timing: &LinkTiming, t: f64) -> bool {
        self.0
            .iter()
            .any(|&[a, b]| timing.effective(a) <= t && t < timing.effective(b))
    }

    /// The effective bounds that fall in [t0, t_end].
    pub fn switch_instants<'a>(&'a self, timing: &'a LinkTiming) -> impl Iterator<Item = f64> + 'a {
        self.0
            .iter()
            .flatten()
            .map(|&t| timing.effective(t))
            .filter(|&t| t >= timing.t0 && t <= timing.t_end)
    }
}

impl TryFrom<Vec<[f64; 2]>> for ActiveIntervals {
    type Error = IntervalError;
    fn try_from(v: Vec<[f64; 2]>) -> Result<Self, Self::Error> {
        Self::new(v)
    }
}

impl From<ActiveIntervals> for Vec<[f64; 2]> {
    fn from(a: ActiveIntervals) -> Self {
        a.0
    }
}

// ---------------------------------------------------------------------------------------------
// Settings
// ---------------------------------------------------------------------------------------------

#[derive(Debug, Error, Clone, PartialEq)]
/// Why link settings are not usable; agents and edges are named 1-based.
pub enum LinkError {
    #[error("the run's times are not usable: t0 = {t0}, t_end = {t_end}")]
    /// The run's t0 or t_end is not finite, or t_end ≤ t0.
    Timing {
        /// Start of the run.
        t0: f64,
        /// End of the run.
        t_end: f64,
    },
    #[error("sample periods are given for {got} agents, the network has {want}")]
    /// The number of sample periods differs from the number of agents.
    Periods {
        /// What was given.
        got: usize,
        /// What was expected.
        want: usize,
    },
    #[error("agent {agent}: sample_period = {value} must be a finite number ≥ 0")]
    /// A sample period that is negative or not finite.
    BadPeriod {
        /// The agent, 1-based.
        agent: usize,
        /// The value given.
        value: f64,
    },
    #[error(
        "agent {agent}: sample_period = {value:e} s is below the smallest period {min:e} s \
         (4 × the skipped interval before T, and 1e-12 of the run's time scale)"
    )]
    /// A sample period too small for the run's time scale.
    PeriodTooSmall {
        /// The agent, 1-based.
        agent: usize,
        /// The value given.
        value: f64,
        /// The smallest period allowed.
        min: f64,
    },
    #[error("edge {a}–{b}: agent {agent} is not in the network of {n} agents")]
    /// An edge names an agent outside the network.
    AgentOutOfRange {
        /// One end of the edge, 1-based.
        a: usize,
        /// The other end, 1-based.
        b: usize,
        /// The agent, 1-based.
        agent: usize,
        /// Number of agents.
        n: usize,
    },
    #[error("edge {a}–{b}: an edge needs two different agents")]
    /// An edge from an agent to itself.
    SelfLoop {
        /// One end of the edge, 1-based.
        a: usize,
        /// The other end, 1-based.
        b: usize,
    },
    #[error("edge {a}–{b} is given twice")]
    /// The same undirected edge twice.
    DuplicateEdge {
        /// One end of the edge, 1-based.
        a: usize,
        /// The other end, 1-based.
        b: usize,
    },
    #[error("link {sender} → {receiver}: delay = {value} must be a finite number ≥ 0")]
    /// A delay that is negative or not finite.
    BadDelay {
        /// Sender, 1-based.
        sender: usize,
        /// Receiver, 1-based.
        receiver: usize,
        /// The value given.
        value: f64,
    },
    #[error("link {sender} → {receiver}: loss = {value} must be a probability in [0, 1)")]
    /// A loss probability outside [0, 1).
    BadLoss {
        /// Sender, 1-based.
        sender: usize,
        /// Receiver, 1-based.
        receiver: usize,
        /// The value given.
        value: f64,
    },
    #[error(
        "link {sender} → {receiver}: {what} = {value} needs a sampled sender, but agent {sender} \
         has sample_period = 0 (continuous)"
    )]
    /// A delay or loss on a link whose sender is continuous.
    NeedsSampling {
        /// Sender, 1-based.
        sender: usize,
        /// Receiver, 1-based.
        receiver: usize,
        /// Which setting (delay or loss).
        what: &'static str,
        /// The value given.
        value: f64,
    },
    #[error("edge {a}–{b}: active: {source}")]
    /// The edge's `active` intervals are not usable.
    Active {
        /// One end of the edge, 1-based.
        a: usize,
        /// The other end, 1-based.
        b: usize,
        /// What is wrong with them.
        source: IntervalError,
    },
    #[error("agent {receiver}: agent {sender} is not one of its neighbours")]
    /// A receiver was given a sender that is not its neighbour.
    NotALink {
        /// Sender, 1-based.
        sender: usize,
        /// Receiver, 1-based.
        receiver: usize,
    },
    #[error("agent {receiver}: {got} initial values for {slots} neighbours of dimension {n}")]
    /// Initial held values of the wrong length.
    InitialShape {
        /// Receiver, 1-based.
        receiver: usize,
        /// What was given.
        got: usize,
        /// Number of neighbours.
        slots: usize,
        /// Values per neighbour (the state dimension).
        n: usize,
    },
    #[error("link {sender} → {receiver}: the sender is continuous and sends no samples")]
    /// A sample offered on a link whose sender sends none.
    Continuous {
        /// Sender, 1-based.
        sender: usize,
        /// Receiver, 1-based.
        receiver: usize,
    },
    #[error("link {sender} → {receiver}: sample {got} came before sample {want}")]
    /// Samples must come in order on each link.
    OutOfOrder {
        /// Sender, 1-based.
        sender: usize,
        /// Receiver, 1-based.
        receiver: usize,
        /// What was expected.
        want: u64,
        /// What was given.
        got: u64,
    },
    #[error("link {sender} → {receiver}: sample {k} has {got} values, expected {want}")]
    /// A sample with the wrong number of values.
    SampleShape {
        /// Sender, 1-based.
        sender: usize,
        /// Receiver, 1-based.
        receiver: usize,
        /// Sample index.
        k: u64,
        /// What was given.
        got: usize,
        /// What was expected.
        want: usize,
    },
    #[error("link {sender} → {receiver}: sample {k} arrives by t = {t} but has not been received")]
    /// A sample due by now has not been received.
    MissingSample {
        /// Sender, 1-based.
        sender: usize,
        /// Receiver, 1-based.
        receiver: usize,
        /// Sample index.
        k: u64,
        /// Grid time.
        t: f64,
    },
    #[error(
        "link {sender} → {receiver}: sample {k} arrives at {arrival}, which is not a grid point \
         (the next one is {t})"
    )]
    /// A sample's arrival instant fell between grid points.
    MissedInstant {
        /// Sender, 1-based.
        sender: usize,
        /// Receiver, 1-based.
        receiver: usize,
        /// Sample index.
        k: u64,
        /// Its arrival instant.
        arrival: f64,
        /// Grid time.
        t: f64,
    },
    #[error("agent {receiver}: time went back from {from} to {to}")]
    /// Time moved backwards at a receiver.
    TimeWentBack {
        /// Receiver, 1-based.
        receiver: usize,
        /// The receiver's time before.
        from: f64,
        /// The time offered.
        to: f64,
    },
}

/// Delay and loss of one direction of an edge.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Direction {
    /// Seconds, constant; > 0 needs a sampled sender.
    pub delay: f64,
    /// Probability in [0, 1); > 0 needs a sampled sender.
    pub loss: f64,
}

/// The link settings of one undirected edge of the graph. [`LinkModel::new`] takes them in the
/// order of `[network].edges`, which then numbers edges in epochs and links in counts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EdgeLinks {
    /// 0-based agents.
    pub between: [usize; 2],
    /// The link `between[0]` → `between[1]`.
    pub forward: Direction,
    /// The link `between[1]` → `between[0]`.
    pub backward: Direction,
    /// `None`: the edge is always there.
    pub active: Option<ActiveIntervals>,
}

/// Everything about one directed link j → i; what an agent process needs of its links.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DirectedLink {
    /// j, 0-based.
    pub sender: usize,
    /// i, 0-based.
    pub receiver: usize,
    /// Index of the undirected edge in the model.
    pub edge: usize,
    /// Ts of the sender; 0 = continuous.
    pub sample_period: f64,
    /// Seconds, constant (see [`Direction::delay`]).
    pub delay: f64,
    /// Probability in [0, 1) (see [`Direction::loss`]).
    pub loss: f64,
    /// `None`: the link is always there.
    pub active: Option<ActiveIntervals>,
}

/// Samples on one directed link up to some time.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct LinkCounts {
    /// Samples taken by the sender (sampling instant ≤ t).
    pub sent: u64,
    /// Of those, arrived (arrival instant ≤ t) and not dropped.
    pub delivered: u64,
    /// Of those, dropped by the loss decision.
    pub dropped: u64,
    /// Neither yet: sent − delivered − dropped.
    pub in_flight: u64,
}

impl DirectedLink {
    /// The sender samples (Ts > 0) instead of sending continuously.
    pub fn is_sampled(&self) -> bool {
        is_sampling(self.sample_period)
    }

    /// The loss decision for sample k.
    pub fn dropped(&self, seed: u64, k: u64) -> bool {
        dropped(
            seed,
            self.receiver as u64 + 1,
            self.sender as u64 + 1,
            k,
            self.loss,
        )
    }

    /// The grid instant at which sample k reaches the receiver.
    pub fn arrival_instant(&self, timing: &LinkTiming, k: u64) -> f64 {
        timing.arrival_instant(self.sample_period, self.delay, k)
    }

    /// The last sample that has arrived by grid time `t`, if any.
    pub fn latest_arrival(&self, timing: &LinkTiming, t: f64) -> Option<u64> {
        timing.latest_arrival(self.sample_period, self.delay, t)
    }

    /// a_ij(t) ≠ 0?
    pub fn is_active(&self, timing: &LinkTiming, t: f64) -> bool {
        self.active.as_ref().is_none_or(|a| a.is_active(timing, t))
    }

    /// Samples in flight at once when each is received at its sampling instant:
    /// at most ⌈d/Ts⌉ + 1 (0 for a continuous link).
    pub fn in_flight_bound(&self) -> usize {
        if self.is_sampled() {
            (self.delay / self.sample_period).ceil() as usize + 1
        } else {
            0
        }
    }

    /// The counts at time t, from the settings alone.
    pub fn counts(&self, timing: &LinkTiming, seed: u64, t: f64) -> LinkCounts {
        let sent = timing.samples_by(self.sample_period, t);
        let arrived = self.latest_arrival(timing, t).map_or(0, |k| k + 1);
        let (mut dropped, mut dropped_arrived) = (0, 0);
        for k in (0..sent).filter(|&k| self.dropped(seed, k)) {
            dropped += 1;
            if k < arrived {
                dropped_arrived += 1;
            }
        }
        let delivered = arrived - dropped_arrived;
        LinkCounts {
            sent,
            delivered,
            dropped,
            in_flight: sent - delivered - dropped,
        }
    }

    /// The indices of the samples dropped among those sent by time t.
    pub fn dropped_samples(
        &self,
        timing: &LinkTiming,
        seed: u64,
        t: f64,
    ) -> impl Iterator<Item = u64> + '_ {
        (0..timing.samples_by(self.sample_period, t)).filter(move |&k| self.dropped(seed, k))
    }

    /// Checks the sender's period, and delay and loss against it.
    fn check(&self, timing: &LinkTiming) -> Result<(), LinkError> {
        check_period(timing, self.sender, self.sample_period)?;
        let (sender, receiver) = (self.sender + 1, self.receiver + 1);
        if !(self.delay.is_finite() && self.delay >= 0.0) {
            return Err(LinkError::BadDelay {
                sender,
                receiver,
                value: self.delay,
            });
        }
        if !(self.loss >= 0.0 && self.loss < 1.0) {
            return Err(LinkError::BadLoss {
                sender,
                receiver,
                value: self.loss,
            });
        }
        if !self.is_sampled() {
            for (what, value) in [("delay", self.delay), ("loss", self.loss)] {
                if value > 0.0 {
                    return Err(LinkError::NeedsSampling {
                        sender,
                        receiver,
                        what,
                        value,
                    });
                }
            }
        }
        Ok(())
    }
}

/// A sample period is 0 (continuous) or at least [`LinkTiming::min_sample_period`].
fn check_period(timing: &LinkTiming, agent: usize, value: f64) -> Result<(), LinkError> {
    if !(value.is_finite() && value >= 0.0) {
        return Err(LinkError::BadPeriod {
            agent: agent + 1,
            value,
        });
    }
    let min = timing.min_sample_period();
    if value > 0.0 && value < min {
        return Err(LinkError::PeriodTooSmall {
            agent: agent + 1,
            value,
            min,
        });
    }
    Ok(())
}

/// A time span over which the set of active edges is constant.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Epoch {
    /// Start of the epoch.
    pub start: f64,
    /// The next epoch's start, or t_end for the last one.
    pub end: f64,
    /// Per edge of the model, in its order.
    pub active: Vec<bool>,
}

/// The link settings of a whole network.
#[derive(Debug, Clone, PartialEq)]
pub struct LinkModel {
    timing: LinkTiming,
    seed: u64,
    sample_periods: Vec<f64>,
    /// Two per edge: 2e is between[0] → between[1], 2e + 1 the reverse.
    links: Vec<DirectedLink>,
}

impl LinkModel {
    /// Validates the settings; `sample_periods` has one entry per agent (0 = continuous).
    pub fn new(
        timing: LinkTiming,
        seed: u64,
        sample_periods: Vec<f64>,
        edges: Vec<EdgeLinks>,
    ) -> Result<Self, LinkError> {
        let (t0, t_end) = (timing.t0, timing.t_end);
        if !(t0.is_finite() && t_end.is_finite() && t_end >= t0) {
            return Err(LinkError::Timing { t0, t_end });
        }
        for (k, &value) in sample_periods.iter().enumerate() {
            check_period(&timing, k, value)?;
        }
        let n = sample_periods.len();
        let mut links = Vec::with_capacity(2 * edges.len());
        let mut seen = std::collections::HashSet::new();
        for (e, edge) in edges.into_iter().enumerate() {
            let [a, b] = edge.between;
            let (a1, b1) = (a + 1, b + 1);
            if let Some(&agent) = edge.between.iter().find(|&&x| x >= n) {
                return Err(LinkError::AgentOutOfRange {
                    a: a1,
                    b: b1,
                    agent: agent + 1,
                    n,
                });
            }
            if a == b {
                return Err(LinkError::SelfLoop { a: a1, b: b1 });
            }
            if !seen.insert((a.min(b), a.max(b))) {
                return Err(LinkError::DuplicateEdge { a: a1, b: b1 });
            }
            for (sender, receiver, dir) in [(a, b, edge.forward), (b, a, edge.backward)] {
                let link = DirectedLink {
                    sender,
                    receiver,
                    edge: e,
                    sample_period: sample_periods[sender],
                    delay: dir.delay,
                    loss: dir.loss,
                    active: edge.active.clone(),
                };
                link.check(&timing)?;
                links.push(link);
            }
        }
        Ok(Self {
            timing,
            seed,
            sample_periods,
            links,
        })
    }

    /// The run's time frame.
    pub fn timing(&self) -> &LinkTiming {
        &self.timing
    }

    /// The seed of the loss decisions.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// Ts of `agent`, 0 for a continuous sender.
    pub fn sample_period(&self, agent: usize) -> f64 {
        self.sample_periods[agent]
    }

    /// Ts of every agent, 0 for continuous senders.
    pub fn sample_periods(&self) -> &[f64] {
        &self.sample_periods
    }

    /// Every directed link, two per edge in edge order.
    pub fn links(&self) -> &[DirectedLink] {
        &self.links
    }

    /// No sampled sender and no switching edge: exactly the continuous protocol of §4 and §8.
    pub fn is_continuous(&self) -> bool {
        self.links
            .iter()
            .all(|l| !l.is_sampled() && l.active.is_none())
    }

    /// The directed link `sender` → `receiver`, if the graph has it.
    pub fn link(&self, sender: usize, receiver: usize) -> Option<&DirectedLink> {
        self.links
            .iter()
            .find(|l| l.sender == sender && l.receiver == receiver)
    }

    /// The links into `receiver`, in the order of `senders`.
    pub fn incoming(
        &self,
        receiver: usize,
        senders: &[usize],
    ) -> Result<Vec<DirectedLink>, LinkError> {
        senders
            .iter()
            .map(|&sender| {
                self.link(sender, receiver)
                    .cloned()
                    .ok_or(LinkError::NotALink {
                        sender: sender + 1,
                        receiver: receiver + 1,
                    })
            })
            .collect()
    }

    /// The index of the sample `agent` takes at grid time t, if t is one of its sampling instants.
    pub fn sample_at(&self, agent: usize, t: f64) -> Option<u64> {
        self.timing.sample_at(self.sample_periods[agent], t)
    }

    /// An upper bound of `instants().len()` without enumerating them, for a step budget.
    pub fn instant_count_bound(&self) -> f64 {
        let span = self.timing.t_end - self.timing.t0;
        let samples = |ts: f64| span / ts + 2.0;
        let periods: f64 = self
            .sample_periods
            .iter()
            .filter(|&&ts| ts > 0.0)
            .map(|&ts| samples(ts))
            .sum();
        let arrivals: f64 = self
            .delay_groups()
            .iter()
            .map(|g| samples(self.links[g[0]].sample_period))
            .sum();
        let switches: usize = self
            .links
            .iter()
            .step_by(2)
            .filter_map(|l| l.active.as_ref())
            .map(|a| 2 * a.intervals().len())
            .sum();
        periods + arrivals + switches as f64
    }

    /// Every instant the clock has to land on, sorted, equal values once (docs/model.md §10.3):
    /// the sampling instants of every sampled sender, the arrival instants of every sample that
    /// at least one link with a delay > 0 delivers within the run, and the switch instants.
    pub fn instants(&self) -> Vec<f64> {
        let timing = &self.timing;
        let mut out = Vec::new();
        for &ts in self.sample_periods.iter().filter(|&&ts| ts > 0.0) {
            out.extend((0..timing.sample_count(ts)).map(|k| timing.sample_instant(ts, k)));
        }
        for group in self.delay_groups() {
            let first = &self.links[group[0]];
            for k in 0..timing.sample_count(first.sample_period) {
                let a = first.arrival_instant(timing, k);
                if a > timing.t_end {
                    break;
                }
                if group.iter().any(|&l| !self.links[l].dropped(self.seed, k)) {
                    out.push(a);
                }
            }
        }
        for l in self.links.iter().step_by(2) {
            if let Some(active) = &l.active {
                out.extend(active.switch_instants(timing));
            }
        }
        out.sort_by(f64::total_cmp);
        out.dedup();
        out
    }

    /// Indices of the sampled links with a delay > 0, grouped by (sender, delay): the links of a
    /// group share their arrival instants.
    fn delay_groups(&self) -> Vec<Vec<usize>> {
        let mut groups: Vec<Vec<usize>> = Vec::new();
        for (k, l) in self.links.iter().enumerate() {
            if !(l.is_sampled() && l.delay > 0.0) {
                continue;
            }
            let same = |g: &&mut Vec<usize>| {
                let m = &self.links[g[0]];
                m.sender == l.sender && m.delay.to_bits() == l.delay.to_bits()
            };
            match groups.iter_mut().find(same) {
                Some(g) => g.push(k),
                None => groups.push(vec![k]),
            }
        }
        groups
    }

    /// The switch instants in [t0, t_end], sorted, equal values once (for figures and records).
    pub fn switch_instants(&self) -> Vec<f64> {
        let mut out: Vec<f64> = self
            .links
            .iter()
            .step_by(2)
            .filter_map(|l| l.active.as_ref())
            .flat_map(|a| a.switch_instants(&self.timing))
            .collect();
        out.sort_by(f64::total_cmp);
        out.dedup();
        out
    }

    /// The topology epochs covering [t0, t_end]; one epoch when no edge switches.
    pub fn epochs(&self) -> Vec<Epoch> {
        let timing = &self.timing;
        let edges: Vec<&DirectedLink> = self.links.iter().step_by(2).collect();
        let mut starts = vec![timing.t0];
        starts.extend(
            self.switch_instants()
                .into_iter()
                .filter(|&t| t > timing.t0 && t < timing.t_end),
        );
        let mut epochs: Vec<Epoch> = Vec::with_capacity(starts.len());
        for (k, &start) in starts.iter().enumerate() {
            let end = starts.get(k + 1).copied().unwrap_or(timing.t_end);
            let active: Vec<bool> = edges.iter().map(|l| l.is_active(timing, start)).collect();
            match epochs.last_mut() {
                Some(last) if last.active == active => last.end = end,
                _ => epochs.push(Epoch { start, end, active }),
            }
        }
        epochs
    }

    /// Every directed link's counts at time t, in link order.
    pub fn counts(&self, t: f64) -> Vec<LinkCounts> {
        self.links
            .iter()
            .map(|l| l.counts(&self.timing, self.seed, t))
            .collect()
    }
}

// ---------------------------------------------------------------------------------------------
// Held values at a receiver
// ---------------------------------------------------------------------------------------------

/// What a receiver saw on one link (a cross-check of [`LinkCounts`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct HeldCounts {
    /// Samples pushed (in order, from 0).
    pub received: u64,
    /// Of those, dropped by the loss decision.
    pub dropped: u64,
    /// Of those, arrived and now or once held.
    pub delivered: u64,
}

#[derive(Debug, Clone)]
struct Slot {
    link: DirectedLink,
    held: Vec<f64>,
    /// (k, arrival instant) of the samples received and not yet arrived, oldest first.
    pending: VecDeque<(u64, f64)>,
    /// Their values, n each, in the same order.
    pending_values: VecDeque<f64>,
    counts: HeldCounts,
}

/// Receiver i's view of its incoming links: the zero-order hold x̄_ij(t) of the latest sample
/// that has arrived by t (x̂_j(t0) before the first arrival), and a_ij(t).
///
/// Per grid point t, in this order: `push` every sample a neighbour took up to t that has not
/// been pushed (at the latest the one `required_sample` names), then `advance_to(t)`, then read
/// `held`. Memory per link is the samples received and not yet arrived: ⌈d/Ts⌉ + 1 when each is
/// pushed at its sampling instant.
#[derive(Debug, Clone)]
pub struct HeldLinks {
    timing: LinkTiming,
    seed: u64,
    receiver: usize,
    n: usize,
    slots: Vec<Slot>,
    t: f64,
}

impl HeldLinks {
    /// `links` in slot order (all into one receiver); `initial` holds x̂_j(t0) of each slot's
    /// sender, n values per slot (ignored for continuous slots).
    pub fn new(
        timing: LinkTiming,
        seed: u64,
        receiver: usize,
        links: Vec<DirectedLink>,
        initial: &[f64],
        n: usize,
    ) -> Result<Self, LinkError> {
        if initial.len() != links.len() * n {
            return Err(LinkError::InitialShape {
                receiver: receiver + 1,
                got: initial.len(),
                slots: links.len(),
                n,
            });
        }
        let mut slots = Vec::with_capacity(links.len());
        for (s, link) in links.into_iter().enumerate() {
            if link.receiver != receiver {
                return Err(LinkError::NotALink {
                    sender: link.sender + 1,
                    receiver: receiver + 1,
                });
            }
            link.check(&timing)?;
            let bound = link.in_flight_bound();
            slots.push(Slot {
                held: initial[s * n..(s + 1) * n].to_vec(),
                pending: VecDeque::with_capacity(bound),
                pending_values: VecDeque::with_capacity(bound * n),
                counts: HeldCounts::default(),
                link,
            });
        }
        Ok(Self {
            timing,
            seed,
            receiver,
            n,
            slots,
            t: f64::NEG_INFINITY,
        })
    }

    /// Number of incoming links (slots).
    pub fn len(&self) -> usize {
        self.slots.len()
    }

    /// Whether the receiver has no incoming link.
    pub fn is_empty(&self) -> bool {
        self.slots.is_empty()
    }

    /// The directed link of `slot`.
    pub fn link(&self, slot: usize) -> &DirectedLink {
        &self.slots[slot].link
    }

    /// false: the receiver uses the sender's stage estimates, exactly as without links.
    pub fn is_sampled(&self, slot: usize) -> bool {
        self.slots[slot].link.is_sampled()
    }

    /// a_ij(t) ≠ 0?
    pub fn is_active(&self, slot: usize, t: f64) -> bool {
        self.slots[slot].link.is_active(&self.timing, t)
    }

    /// The next sample index `push` expects on this slot.
    pub fn next_sample(&self, slot: usize) -> u64 {
        self.slots[slot].counts.received
    }

    /// The last sample that must have been pushed before `advance_to(t)`: the latest one that
    /// arrives by t and is not dropped, if it has not been pushed yet. A receiver waits for
    /// nothing else, so it may run ahead of the sender by the link's delay.
    pub fn required_sample(&self, slot: usize, t: f64) -> Option<u64> {
        let s = &self.slots[slot];
        let mut k = s.link.latest_arrival(&self.timing, t)?;
        let next = s.counts.received;
        while k >= next {
            if !s.link.dropped(self.seed, k) {
                return Some(k);
            }
            k = k.checked_sub(1)?;
        }
        None
    }

    /// Sample k of the slot's sender, with value x̂_j at its sampling instant. Samples come in
    /// order from 0; a dropped one is counted and forgotten.
    pub fn push(&mut self, slot: usize, k: u64, value: &[f64]) -> Result<(), LinkError> {
        let (seed, n) = (self.seed, self.n);
        let s = &mut self.slots[slot];
        let (sender, receiver) = (s.link.sender + 1, s.link.receiver + 1);
        if !s.link.is_sampled() {
            return Err(LinkError::Continuous { sender, receiver });
        }
        if k != s.counts.received {
            return Err(LinkError::OutOfOrder {
                sender,
                receiver,
                want: s.counts.received,
                got: k,
            });
        }
        if value.len() != n {
            return Err(LinkError::SampleShape {
                sender,
                receiver,
                k,
                got: value.len(),
                want: n,
            });
        }
        s.counts.received += 1;
        if s.link.dropped(seed, k) {
            s.counts.dropped += 1;
        } else {
            s.pending
                .push_back((k, s.link.arrival_instant(&self.timing, k)));
            s.pending_values.extend(value);
        }
        Ok(())
    }

    /// Moves to grid time t: every sample that arrives by t is held, the latest one last.
    /// Fails if a sample that arrives by t was not pushed, or one arrived between the previous
    /// grid time and t (the clock missed an instant).
    pub fn advance_to(&mut self, t: f64) -> Result<(), LinkError> {
        if t.is_nan() || t < self.t {
            return Err(LinkError::TimeWentBack {
                receiver: self.receiver + 1,
                from: self.t,
                to: t,
            });
        }
        for slot in 0..self.slots.len() {
            if !self.is_sampled(slot) {
                continue;
            }
            if let Some(k) = self.required_sample(slot, t) {
                let l = &self.slots[slot].link;
                return Err(LinkError::MissingSample {
                    sender: l.sender + 1,
                    receiver: l.receiver + 1,
                    k,
                    t,
                });
            }
            let previous = self.t;
            let s = &mut self.slots[slot];
            while let Some(&(k, arrival)) = s.pending.front() {
                if arrival > t {
                    break;
                }
                if arrival < t && arrival > previous {
                    return Err(LinkError::MissedInstant {
                        sender: s.link.sender + 1,
                        receiver: s.link.receiver + 1,
                        k,
                        arrival,
                        t,
                    });
                }
                s.pending.pop_front();
                for v in &mut s.held {
                    // `pending_values` holds n values per pending sample.
                    *v = s.pending_values.pop_front().unwrap_or(f64::NAN);
                }
                s.counts.delivered += 1;
            }
        }
        self.t = t;
        Ok(())
    }

    /// x̄_ij at the current grid time; `None` for a continuous slot.
    pub fn held(&self, slot: usize) -> Option<&[f64]> {
        let s = &self.slots[slot];
        s.link.is_sampled().then_some(s.held.as_slice())
    }

    /// Samples received and not yet arrived on this slot.
    pub fn in_flight(&self, slot: usize) -> usize {
        self.slots[slot].pending.len()
    }

    /// Sample counts of `slot` so far.
    pub fn counts(&self, slot: usize) -> HeldCounts {
        self.slots[slot].counts
    }
}

#[cfg(test)]
mod tests;
