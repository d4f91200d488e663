//! `solver.tolerance`: the step scale of a run whose `solver.step_scale` is not given
//! (docs/model.md §8, "Tolerance"). One rule, [`choose`], for every command: try the scale,
//! read the error estimate's `overall_relative` (module `crate::results::estimate`), and while
//! it exceeds the tolerance shrink the scale by the scheme-order rule
//! 0.8·(tol/est)^(1/p) (bounded per try) and try again, at most [`MAX_TRIES`] times. One scale
//! for the whole run: every segment's steps (start ramp, pre-T, post-T) scale together.
//!
//! What a try is belongs to the caller: `ptbc simulate` writes its results on each try (so a
//! scenario that meets the tolerance at once costs nothing extra), `ptbc run` and `ptbc sweep`
//! make the estimating pass alone (`crate::simulate::estimate`) before the run. The estimate is
//! the same code and the same numbers either way, so all three end on the same scale.

use crate::clock::Clock;
use crate::scenario::{Scenario, Solver, StepChoice};
use serde::{Deserialize, Serialize};

/// Tries at most: the first scale and three smaller ones.
pub const MAX_TRIES: u32 = 4;

/// Aim below the tolerance by this factor of the step, so that a try usually suffices.
const SAFETY: f64 = 0.8;

/// A try shrinks the scale at most this much: an estimate far off (a coarse grid outside the
/// scheme's asymptotic range) does not send the next try to a needlessly fine grid.
const MAX_SHRINK: f64 = 0.1;

/// summary.json `step_control`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StepControl {
    /// `solver.tolerance`.
    pub tolerance: f64,
    /// The step scale the run used.
    pub step_scale: f64,
    /// `given`, `chosen` (with `tries`) or `unchosen`.
    #[serde(flatten)]
    pub choice: StepChoice,
    /// Whether the run's `overall_relative` is at most the tolerance; absent without an
    /// estimate.
    pub met: Option<bool>,
}

impl StepControl {
    /// For a run with these solver settings, before its estimate is known.
    pub fn of(solver: &Solver) -> Self {
        Self {
            tolerance: solver.tolerance,
            step_scale: solver.step_scale,
            choice: solver.step_choice,
            met: None,
        }
    }
}

/// The next scale after a try at `scale` whose estimate `estimate` exceeds `tolerance`, for a
/// scheme of `order`.
pub fn next_scale(scale: f64, estimate: f64, tolerance: f64, order: u32) -> f64 {
    let factor = SAFETY * (tolerance / estimate).powf(1.0 / f64::from(order));
    scale * factor.clamp(MAX_SHRINK, SAFETY)
}

/// The try [`choose`] ended on: its scenario (with the scale and [`StepChoice`]), clock and
/// outcome.
#[derive(Debug)]
pub struct Chosen<T> {
    /// The scenario on the chosen steps.
    pub scenario: Scenario,
    /// Its clock.
    pub clock: Clock,
    /// What the last try returned.
    pub outcome: T,
}

/// Runs `attempt` on `scenario` (whose grid is `clock`) and, unless `solver.step_scale` was
/// given, on smaller scales while its estimate (the second value it returns; `None` when there
/// is none, which ends the search) exceeds the tolerance. A scale whose grid the clock refuses
/// (beyond `solver.max_steps`) is not tried: the last try stands.
pub fn choose<T, E>(
    scenario: &Scenario,
    clock: Clock,
    mut attempt: impl FnMut(&Scenario, &Clock) -> Result<(T, Option<f64>), E>,
) -> Result<Chosen<T>, E> {
    let solver = &scenario.solver;
    if solver.step_choice == StepChoice::Given {
        let (outcome, _) = attempt(scenario, &clock)?;
        return Ok(Chosen {
            scenario: scenario.clone(),
            clock,
            outcome,
        });
    }
    let (tolerance, order) = (solver.tolerance, solver.scheme.order());
    let mut s = scenario.with_step_scale(solver.step_scale, StepChoice::Chosen { tries: 1 });
    let (mut clock, mut tries) = (clock, 1);
    loop {
        let (outcome, estimate) = attempt(&s, &clock)?;
        let next = match estimate {
            Some(e) if e > tolerance && tries < MAX_TRIES => {
                let scale = next_scale(s.solver.step_scale, e, tolerance, order);
                let next = s.with_step_scale(scale, StepChoice::Chosen { tries: tries + 1 });
                Clock::new(&next).ok().map(|c| (next, c))
            }
            _ => None,
        };
        let Some((next, next_clock)) = next else {
            return Ok(Chosen {
                scenario: s,
                clock,
                outcome,
            });
        };
        (s, clock, tries) = (next, next_clock, tries + 1);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The fourth-order rule, bounded: a near miss shrinks by the safety factor, a far one by
    /// at most 10×.
    #[test]
    fn the_scale_shrinks_by_the_order_rule_within_bounds() {
        let s = next_scale(1.0, 16e-8, 1e-8, 4);
        assert!((s - 0.4).abs() < 1e-12, "{s}");
        assert!((0.79..0.8).contains(&next_scale(1.0, 1.01e-8, 1e-8, 4)));
        assert_eq!(next_scale(1.0, 1.0, 1e-8, 4), 0.1);
        assert!((next_scale(1.0, 4e-8, 1e-8, 1) - 0.2).abs() < 1e-12);
    }
}
