//! `solver.tolerance`: the step scale of a run whose `solver.step_scale` is not given
//! (docs/model.md §8, "Tolerance"). One rule, [`choose`], for every command: try the scale,
//! read the error estimate's `overall_relative` (module `crate::results::estimate`), and while
//! it exceeds the tolerance shrink the scale by the scheme-order rule
//! 0.8·(tol/est)^(1/p) (bounded per try) and try again, at most [`MAX_TRIES`] times. One scale
//! for the whole run: every segment's steps (start ramp, pre-T, post-T) scale together.
//!
//! Two guards keep a tolerance that smaller steps cannot meet from buying a huge grid: a
//! shrink that did not lower the estimate by at least the square root of what the scheme's
//! order predicts ends the search on the finer try (the estimate is not in the asymptotic
//! range: round-off, or a feature the grids do not resolve), and no try is made on a grid
//! beyond [`BUDGET`]× the first try's (or `solver.max_steps`). Either way the run says so
//! (summary.json `step_control.met` false with its `reason`). Quantities at their round-off
//! floor do not drive the search at all: `overall_relative` leaves them out.
//!
//! What a try is belongs to the caller: `ptbc simulate` writes its results on each try and a
//! row of `ptbc sweep` is its last try (so a scenario that meets the tolerance at once costs
//! nothing extra), `ptbc run` makes the estimating pass alone (`crate::simulate::estimate`)
//! before the distributed run. The estimate is the same code and the same numbers either way,
//! so all three end on the same scale.

use crate::clock::Clock;
use crate::scenario::{Scenario, Solver, StepChoice, StepStop};
use serde::{Deserialize, Serialize};

/// Tries at most: the first scale and three smaller ones.
pub const MAX_TRIES: u32 = 4;

/// No try on a grid of more than this many times the first try's steps.
pub const BUDGET: u64 = 16;

/// Aim below the tolerance by this factor of the step, so that a try usually suffices.
const SAFETY: f64 = 0.8;

/// A try shrinks the scale at most this much: an estimate far off (a coarse grid outside the
/// scheme's asymptotic range) does not send the next try to a needlessly fine grid.
const MAX_SHRINK: f64 = 0.1;

/// A shrink must lower the estimate by at least the predicted factor to this power (half the
/// scheme's order observed) for the rule to be trusted with another.
const ASYMPTOTIC_POWER: f64 = 0.5;

/// summary.json `step_control`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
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
    /// Why the tolerance was not met, in words; absent when it was (or without an estimate).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
}

impl StepControl {
    /// For a run with these solver settings, before its estimate is known.
    pub fn of(solver: &Solver) -> Self {
        Self {
            tolerance: solver.tolerance,
            step_scale: solver.step_scale,
            choice: solver.step_choice,
            met: None,
            reason: solver.step_stop.map(|s| s.to_string()),
        }
    }

    /// Records the run's `overall_relative` (`None`: no estimate).
    pub fn judge(&mut self, overall_relative: Option<f64>) {
        self.met = overall_relative.map(|e| e <= self.tolerance);
        if self.met == Some(false) && self.reason.is_none() {
            self.reason = Some(match self.choice {
                StepChoice::Given => {
                    "solver.step_scale is given: it is used as it is, the tolerance does not \
                     choose the steps"
                        .into()
                }
                StepChoice::Unchosen => "the step scale was not chosen for the tolerance".into(),
                StepChoice::Chosen { .. } => {
                    "the estimate of this run is above the one its scale was chosen on".into()
                }
            });
        }
        if self.met == Some(true) {
            self.reason = None;
        }
    }
}

/// The next scale after a try at `scale` whose estimate `estimate` exceeds `tolerance`, for a
/// scheme of `order`.
pub fn next_scale(scale: f64, estimate: f64, tolerance: f64, order: u32) -> f64 {
    let factor = SAFETY * (tolerance / estimate).powf(1.0 / f64::from(order));
    scale * factor.clamp(MAX_SHRINK, SAFETY)
}

/// One try: its scale and estimate.
#[derive(Debug, Clone, Copy)]
struct Try {
    scale: f64,
    estimate: f64,
}

/// After try number `tries` (`now`, following `before`): the next scale, or why there is none
/// (`Err(None)`: the tolerance is met).
fn after(
    before: Option<Try>,
    now: Try,
    (tolerance, order): (f64, u32),
    tries: u32,
) -> Result<f64, Option<StepStop>> {
    if now.estimate <= tolerance {
        return Err(None);
    }
    if let Some(b) = before {
        let predicted = (b.scale / now.scale).powi(order as i32);
        let fell = b.estimate / now.estimate;
        if fell < predicted.powf(ASYMPTOTIC_POWER) {
            return Err(Some(StepStop::NotAsymptotic {
                shrink: b.scale / now.scale,
                fell,
                predicted,
            }));
        }
    }
    if tries >= MAX_TRIES {
        return Err(Some(StepStop::Tries));
    }
    Ok(next_scale(now.scale, now.estimate, tolerance, order))
}

/// The try [`choose`] ended on: its scenario (with the scale, [`StepChoice`] and any
/// [`StepStop`]), clock and outcome.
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
/// is none, which ends the search) exceeds the tolerance, within the guards of the module doc.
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
    let rule = (solver.tolerance, solver.scheme.order());
    let first = (solver.step_scale, clock.steps() as u64);
    let budget = BUDGET.saturating_mul(first.1).min(solver.max_steps);
    let mut s = scenario.with_step_scale(first.0, StepChoice::Chosen { tries: 1 });
    let (mut clock, mut tries, mut before) = (clock, 1, None);
    loop {
        let (outcome, estimate) = attempt(&s, &clock)?;
        let next = match estimate {
            None => Err(None),
            Some(estimate) => {
                let now = Try {
                    scale: s.solver.step_scale,
                    estimate,
                };
                let next = after(before, now, rule, tries);
                before = Some(now);
                next.and_then(|scale| {
                    let next = s.with_step_scale(scale, StepChoice::Chosen { tries: tries + 1 });
                    within_budget(next, first, budget)
                })
            }
        };
        match next {
            Ok((next, next_clock)) => (s, clock, tries) = (next, next_clock, tries + 1),
            Err(stop) => {
                s.solver.step_stop = stop;
                return Ok(Chosen {
                    scenario: s,
                    clock,
                    outcome,
                });
            }
        }
    }
}

/// `next` with its clock when its grid is within `budget` steps (the first try's scale and
/// steps being `first`), else the stop that says why not.
fn within_budget(
    next: Scenario,
    first: (f64, u64),
    budget: u64,
) -> Result<(Scenario, Clock), Option<StepStop>> {
    let scale = next.solver.step_scale;
    // Steps scale as 1/step_scale: known before the grid is built.
    let about = (first.1 as f64 * first.0 / scale).ceil();
    let stop = |steps: u64| {
        Some(StepStop::Budget {
            scale,
            steps,
            budget,
        })
    };
    if about > budget as f64 {
        return Err(stop(about as u64));
    }
    match Clock::new(&next) {
        Ok(clock) if clock.steps() as u64 <= budget => Ok((next, clock)),
        Ok(clock) => Err(stop(clock.steps() as u64)),
        Err(_) => Err(stop(about as u64)),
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

    /// The paper example, its scale unchosen, and the fake try `estimate(scale)` made on it:
    /// the scales tried and where the search ended.
    fn search(estimate: impl Fn(f64) -> f64) -> (Vec<f64>, Chosen<()>) {
        let s = Scenario::paper_example().unwrap();
        assert_eq!(s.solver.step_choice, StepChoice::Unchosen);
        let clock = Clock::new(&s).unwrap();
        let mut tried = Vec::new();
        let chosen = choose(&s, clock, |s, c| {
            assert_eq!(c.steps(), Clock::new(s).unwrap().steps());
            tried.push(s.solver.step_scale);
            Ok::<_, ()>(((), Some(estimate(s.solver.step_scale))))
        })
        .unwrap();
        (tried, chosen)
    }

    /// An estimate that does not fall with the step (a round-off floor above the tolerance):
    /// one shrink, then the search stops on the finer try and says why.
    #[test]
    fn an_estimate_that_does_not_fall_stops_the_search() {
        let (tried, chosen) = search(|_| 1e-4);
        assert_eq!(tried, [1.0, 0.1]);
        let solver = &chosen.scenario.solver;
        assert_eq!(solver.step_scale, 0.1);
        assert_eq!(solver.step_choice, StepChoice::Chosen { tries: 2 });
        match solver.step_stop {
            Some(StepStop::NotAsymptotic {
                fell, predicted, ..
            }) => {
                assert_eq!(fell, 1.0);
                assert!((predicted - 1e4).abs() < 1e-6, "{predicted}");
            }
            other => panic!("{other:?}"),
        }
        let mut c = StepControl::of(solver);
        c.judge(Some(1e-4));
        assert_eq!(c.met, Some(false));
        assert!(
            c.reason
                .unwrap()
                .contains("not in the scheme's asymptotic range")
        );
    }

    /// An estimate that falls as the order says but from far above the tolerance: no try on a
    /// grid beyond 16× the first one's; the last one stands.
    #[test]
    fn the_step_budget_ends_the_search() {
        let (tried, chosen) = search(|s| 1e3 * s.powi(4));
        assert_eq!(tried, [1.0, 0.1]);
        let solver = &chosen.scenario.solver;
        let first = Clock::new(&Scenario::paper_example().unwrap())
            .unwrap()
            .steps() as u64;
        match solver.step_stop {
            Some(StepStop::Budget {
                scale,
                steps,
                budget,
            }) => {
                assert!((scale - 0.01).abs() < 1e-12, "{scale}");
                assert_eq!(budget, BUDGET * first);
                assert!(steps > budget, "{steps} ≤ {budget}");
            }
            other => panic!("{other:?}"),
        }
        assert!(chosen.clock.steps() as u64 <= BUDGET * first);
    }

    /// A scheme-order estimate near the tolerance: one shrink meets it; one within it at once:
    /// the first scale, no stop.
    #[test]
    fn an_estimate_in_the_asymptotic_range_is_met() {
        let (tried, chosen) = search(|s| 3e-8 * s.powi(4));
        assert_eq!(tried.len(), 2, "{tried:?}");
        assert!((0.5..0.8).contains(&tried[1]), "{tried:?}");
        assert_eq!(chosen.scenario.solver.step_stop, None);
        let (tried, chosen) = search(|_| 1e-9);
        assert_eq!(tried, [1.0]);
        assert_eq!(
            chosen.scenario.solver.step_choice,
            StepChoice::Chosen { tries: 1 }
        );
        assert_eq!(chosen.scenario.solver.step_stop, None);
    }
}
