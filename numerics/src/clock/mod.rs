//! The run's clock (docs/model.md §8): the time grid keyed to the singular gain, and for every grid
//! point the stage times' gains c and g. The coordinator owns it; agents only read entries.
//!
//! Steps are uniform in the "stiffness time" S(t) = ∫ Λ dt, where Λ(t) = A·c(t) + B bounds the
//! fastest mode of the closed loop (A from the disturbance-observer and consensus gains and
//! spectra, B from ρ and ‖Q‖). Before T, c ~ 1/(T + t0 − t), so uniform steps in S are steps in t
//! that shrink geometrically toward T; every point is computed from its index (closed form, or a
//! Newton solve of S(τ) = S_k), never by adding steps. After t0 and after each disturbance onset
//! the steps start small and grow as the stiff observer transient decays, so that transient is
//! resolved accurately and not just stably.
//!
//! A [`Clock`] holds the plan of the grid (`plan`: stiffness bound, segments, restarts, inserted
//! points) and what one walk over it found (length, steps, T− and T); [`Clock::cursor`] walks the
//! grid again, point by point (`cursor`, over the segments of `grid`), in memory independent of
//! its length. The grid itself is never stored: every caller walks it with a cursor.

mod cursor;
mod entry;
mod grid;
mod plan;
#[cfg(test)]
mod tests;
mod windows;

pub use cursor::ClockCursor;
pub use entry::{ClockEntry, ClockError, GridPoint, StepKind};

use crate::scenario::Scenario;
use cursor::Ticks;
use plan::{Plan, Ramps, Stiffness, check_budget};
use serde::{Deserialize, Serialize};

/// The schedule of a run: its plan and its size, the grid itself computed as a cursor walks it.
#[derive(Debug, Clone)]
pub struct Clock {
    plan: Plan,
    count: ClockCount,
    /// With repeated windows, the index of every window's T− (the points whose entry is a
    /// jump), in order; empty otherwise.
    window_ends: Vec<usize>,
    /// A of the fastest-mode bound Λ = A·c + B.
    pub stiffness_a: f64,
    /// B of the fastest-mode bound Λ = A·c + B.
    pub stiffness_b: f64,
}

/// What a walk over the grid finds: its size, steps, T− and T. A process that builds the clock
/// of the same scenario again (the coordinator, from `ptbc run`'s hand-over) takes it instead of
/// walking the grid a second time ([`Clock::with_count`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ClockCount {
    len: usize,
    steps: usize,
    t_minus: usize,
    t_star: usize,
    t_minus_time: f64,
}

impl Clock {
    /// The clock of a validated scenario: the stiffness bound, a refusal when the schedule would
    /// exceed `solver.max_steps`, the plan of its segments, and one walk over the grid that
    /// counts it and checks every step.
    pub fn new(scenario: &Scenario) -> Result<Self, ClockError> {
        Self::build(scenario, None)
    }

    /// The clock of `scenario` with the walk's result `count` taken from an earlier
    /// [`Clock::new`] of the very same scenario (the budget check and the plan are made again;
    /// only the walk is skipped).
    pub fn with_count(scenario: &Scenario, count: ClockCount) -> Result<Self, ClockError> {
        Self::build(scenario, Some(count))
    }

    fn build(scenario: &Scenario, known: Option<ClockCount>) -> Result<Self, ClockError> {
        let stiffness = Stiffness::of(scenario);
        let ramps = Ramps::of(scenario);
        check_budget(scenario, stiffness, ramps)?;
        let plan = Plan::new(scenario, stiffness, ramps);
        // Repeated windows need the walk for their ends (a list too long for the hand-over).
        let repeats = scenario.protocol.repeats();
        let (count, window_ends) = match known {
            Some(c) if !repeats => (c, Vec::new()),
            _ => count(&plan, repeats)?,
        };
        Ok(Self {
            plan,
            count,
            window_ends,
            stiffness_a: stiffness.a,
            stiffness_b: stiffness.b,
        })
    }

    /// What the walk over the grid found, for [`Clock::with_count`].
    pub fn count(&self) -> ClockCount {
        self.count
    }

    /// A walk over the grid from its first point, in memory independent of its length.
    pub fn cursor(&self) -> ClockCursor {
        ClockCursor::new(&self.plan, self.count.len)
    }

    /// Number of grid points.
    pub fn len(&self) -> usize {
        self.count.len
    }

    /// Whether the grid has no points (never, for a clock that was built).
    pub fn is_empty(&self) -> bool {
        self.count.len == 0
    }

    /// Number of integration steps (grid intervals that are integrated).
    pub fn steps(&self) -> usize {
        self.count.steps
    }

    /// Index of T− (the last point before the jump; for the asymptotic protocol the point at T).
    pub fn t_minus_index(&self) -> usize {
        self.count.t_minus
    }

    /// Time of the point at [`Self::t_minus_index`].
    pub fn t_minus(&self) -> f64 {
        self.count.t_minus_time
    }

    /// Index of the point at t0 + T (equal to `t_minus_index` when there is no jump).
    pub fn t_star_index(&self) -> usize {
        self.count.t_star
    }

    /// With `protocol.after_T = "repeat"`, the index of every window's T− the run reaches, in
    /// order (the first is [`Self::t_minus_index`]); empty for every other protocol.
    pub fn window_ends(&self) -> &[usize] {
        &self.window_ends
    }
}

/// Walks the plan's grid once: its size, its T− and T, and a refusal of any step that is
/// negative or not finite, or empty between two points at the same time. Before T a step
/// between two link instants one ulp apart in t can be empty: their remaining times r round to
/// the same double (docs/model.md §8), so the step integrates nothing, which is exact to r's
/// resolution. With `windows`, also the index of every jump (each window's T−).
fn count(plan: &Plan, windows: bool) -> Result<(ClockCount, Vec<usize>), ClockError> {
    let mut ticks = Ticks::new(plan);
    let mut c = ClockCount {
        len: 0,
        steps: 0,
        t_minus: 0,
        t_star: 0,
        t_minus_time: f64::NAN,
    };
    let mut empty_from: Option<f64> = None;
    let mut window_ends = Vec::new();
    while let Some(tick) = ticks.next() {
        let e = &tick.entry;
        if empty_from.take().is_some_and(|t| t == e.t) {
            return Err(ClockError::Degenerate {
                t: e.t,
                why: format!("two grid points at t = {}", e.t),
            });
        }
        if e.kind == StepKind::Step {
            if !(e.h >= 0.0 && e.h.is_finite()) {
                return Err(ClockError::Degenerate {
                    t: e.t,
                    why: format!("step {} has length {:e}", e.index, e.h),
                });
            }
            if e.h == 0.0 {
                empty_from = Some(e.t);
            }
            c.steps += 1;
        }
        if tick.t_minus {
            c.t_minus = c.len;
            c.t_minus_time = e.t;
        }
        if tick.t_star {
            c.t_star = c.len;
        }
        if windows && e.kind == StepKind::Jump {
            window_ends.push(c.len);
        }
        c.len += 1;
    }
    if let Some(t) = ticks.unsorted_at() {
        return Err(ClockError::Degenerate {
            t,
            why: "the grid's points came out of order".into(),
        });
    }
    Ok((c, window_ends))
}
