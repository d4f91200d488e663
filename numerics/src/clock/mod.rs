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
//! its length. [`Clock::entries`] materializes the whole grid for callers that index it.

mod cursor;
mod entry;
mod grid;
mod plan;
#[cfg(test)]
mod tests;

pub use cursor::ClockCursor;
pub use entry::{ClockEntry, ClockError, GridPoint, StepKind};

use crate::scenario::Scenario;
use cursor::Ticks;
use grid::Ramp;
use plan::{Plan, Stiffness, check_budget};
use std::sync::OnceLock;

/// The schedule of a run: its plan and its size, with the grid itself computed on demand.
#[derive(Debug, Clone)]
pub struct Clock {
    plan: Plan,
    count: Count,
    materialized: OnceLock<Materialized>,
    /// A of the fastest-mode bound Λ = A·c + B.
    pub stiffness_a: f64,
    /// B of the fastest-mode bound Λ = A·c + B.
    pub stiffness_b: f64,
}

/// What a walk over the grid finds.
#[derive(Debug, Clone, Copy)]
struct Count {
    len: usize,
    steps: usize,
    t_minus: usize,
    t_star: usize,
    t_minus_time: f64,
}

/// The whole grid in memory (80 bytes a point, and a flag).
#[derive(Debug, Clone)]
struct Materialized {
    entries: Vec<ClockEntry>,
    record: Vec<bool>,
}

impl Clock {
    /// The clock of a validated scenario: the stiffness bound, a refusal when the schedule would
    /// exceed `solver.max_steps`, the plan of its segments, and one walk over the grid that
    /// counts it and checks every step.
    pub fn new(scenario: &Scenario) -> Result<Self, ClockError> {
        let stiffness = Stiffness::of(scenario);
        let ramp = Ramp::of(scenario);
        check_budget(scenario, stiffness, ramp.z_stab)?;
        let plan = Plan::new(scenario, stiffness, ramp);
        let count = count(&plan)?;
        Ok(Self {
            plan,
            count,
            materialized: OnceLock::new(),
            stiffness_a: stiffness.a,
            stiffness_b: stiffness.b,
        })
    }

    /// A walk over the grid from its first point, in memory independent of its length.
    pub fn cursor(&self) -> ClockCursor {
        ClockCursor::new(&self.plan, self.count.len)
    }

    /// Every entry, for callers that index the grid: the first call computes and keeps the whole
    /// grid (80 bytes a point: 1.6 GB at 20 million points). Walk it with [`Self::cursor`]
    /// instead where the points are needed in order.
    pub fn entries(&self) -> &[ClockEntry] {
        &self.materialize().entries
    }

    /// Should grid point k go into trajectory.csv? Materializes the grid as [`Self::entries`]
    /// does; a cursor's [`GridPoint::recorded`] says the same without it.
    pub fn is_recorded(&self, k: usize) -> bool {
        self.materialize().record[k]
    }

    fn materialize(&self) -> &Materialized {
        self.materialized.get_or_init(|| {
            let mut m = Materialized {
                entries: Vec::with_capacity(self.count.len),
                record: Vec::with_capacity(self.count.len),
            };
            for p in self.cursor() {
                m.entries.push(p.entry);
                m.record.push(p.recorded);
            }
            m
        })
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
}

/// Walks the plan's grid once: its size, its T− and T, and a refusal of any step that is empty,
/// negative or not finite.
fn count(plan: &Plan) -> Result<Count, ClockError> {
    let mut ticks = Ticks::new(plan);
    let mut c = Count {
        len: 0,
        steps: 0,
        t_minus: 0,
        t_star: 0,
        t_minus_time: f64::NAN,
    };
    while let Some(tick) = ticks.next() {
        let e = &tick.entry;
        if e.kind == StepKind::Step {
            if !(e.h > 0.0 && e.h.is_finite()) {
                return Err(ClockError::Degenerate {
                    t: e.t,
                    why: format!("step {} has length {:e}", e.index, e.h),
                });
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
        c.len += 1;
    }
    if let Some(t) = ticks.unsorted_at() {
        return Err(ClockError::Degenerate {
            t,
            why: "the grid's points came out of order".into(),
        });
    }
    Ok(c)
}
