//! `solver.tolerance`: the step scales of a run whose `solver.step_scale` is not given
//! (docs/model.md §8, "Tolerance"). One rule, [`choose`], for every command: try the scales,
//! read the error estimate (module `crate::results::estimate`) of each segment of the clock,
//! and while a segment's exceeds the tolerance shrink that segment's scale by the scheme-order
//! rule 0.8·(tol/est)^(1/p) (bounded per try) and try again, at most [`MAX_TRIES`] scales a
//! segment.
//!
//! The segments ([`Segments`]): the prescribed protocol with `after_T = "hold_k1"` has one
//! before T (its checkpoints up to t0 + T judge it; the start ramps at t0 and at the onsets in
//! it scale with it) and one after T (the later checkpoints and t_end). The points after T
//! carry the error made before T as well as their own, so the scale after T shrinks only on a
//! try whose segment before T is done (met, or stopped by a guard): until then its estimate
//! is not its own. Every other run (the asymptotic protocol, repeated windows, a run ending at
//! T, checkpoints on one side of T only) has one scale, judged by `overall_relative`.
//!
//! Three guards, per segment, keep a tolerance that smaller steps cannot meet from buying a
//! huge grid: a shrink that did not lower the segment's estimate by at least the square root of
//! what the scheme's order predicts ends its search on the finer try (the estimate is not in
//! the asymptotic range: round-off, or a feature the grids do not resolve); no segment is
//! tried on more than [`BUDGET`]× its first try's steps (nor the whole grid beyond
//! `solver.max_steps`); and at most [`MAX_TRIES`] scales a segment. Either way the run says so
//! (summary.json `step_control.met` false with its `reason`). Quantities at their round-off
//! floor do not drive the search at all: the estimates leave them out.
//!
//! What a try is belongs to the caller: `ptbc simulate` writes its results on each try and a
//! row of `ptbc sweep` is its last try (so a scenario that meets the tolerance at once costs
//! nothing extra), `ptbc run` makes the estimating pass alone (`crate::simulate::estimate`)
//! before the distributed run. The estimate is the same code and the same numbers either way,
//! so all three end on the same scales.

use crate::clock::{Clock, ClockError};
use crate::results::ErrorEstimate;
use crate::scenario::{ProtocolKind, Scenario, Solver, StepChoice, StepStop};
use serde::{Deserialize, Serialize};

/// Scales a segment tries at most: the first and three smaller ones.
pub const MAX_TRIES: u32 = 4;

/// No segment is tried on more than this many times its first try's steps.
pub const BUDGET: u64 = 16;

/// Aim below the tolerance by this factor of the step, so that a try usually suffices.
const SAFETY: f64 = 0.8;

/// A try shrinks the scale at most this much: an estimate far off (a coarse grid outside the
/// scheme's asymptotic range) does not send the next try to a needlessly fine grid.
const MAX_SHRINK: f64 = 0.1;

/// A shrink must lower the estimate by at least the predicted factor to this power (half the
/// scheme's order observed) for the rule to be trusted with another.
const ASYMPTOTIC_POWER: f64 = 0.5;

/// The segments of a run's clock that get a step scale each.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Segments {
    /// One scale for the whole run, judged by `overall_relative`.
    One,
    /// A scale before T, judged by the checkpoints at or before `t_star` = t0 + T (where the
    /// state is T−'s), and one after it, judged by the later ones and t_end.
    Split {
        /// t0 + T.
        t_star: f64,
    },
}

impl Segments {
    /// The prescribed protocol with `after_T = "hold_k1"` whose estimate has points on both
    /// sides of T is split; every other run has one scale.
    pub fn of(scenario: &Scenario) -> Self {
        let p = &scenario.protocol;
        let s = &scenario.solver;
        let t_star = p.t_star();
        let prescribed = p.kind == ProtocolKind::Prescribed && !p.repeats();
        // t_end is a point of the estimate: after T when the run goes beyond it.
        if prescribed && s.t_end > t_star && s.checkpoints.iter().any(|&t| t <= t_star) {
            Self::Split { t_star }
        } else {
            Self::One
        }
    }
}

/// What one try's error estimate says of each segment: the largest relative error of the
/// quantities that are not round-off-bound at its checkpoints (`None`: no estimate). With
/// [`Segments::One`] both are `overall_relative`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Estimates {
    /// Before T (or the whole run).
    pub pre_t: Option<f64>,
    /// After T (or the whole run).
    pub post_t: Option<f64>,
}

impl Estimates {
    /// The segments' figures of `estimate`, for a run split as `segments`.
    pub fn of(estimate: &ErrorEstimate, segments: Segments) -> Self {
        match segments {
            Segments::One => Self {
                pre_t: estimate.overall_relative,
                post_t: estimate.overall_relative,
            },
            Segments::Split { t_star } => Self {
                pre_t: estimate.relative_where(|t| t <= t_star),
                post_t: estimate.relative_where(|t| t > t_star),
            },
        }
    }
}

/// summary.json `step_control`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepControl {
    /// `solver.tolerance`.
    pub tolerance: f64,
    /// The step scale the run used: before T, and after it too unless `post_T_step_scale`
    /// says otherwise.
    pub step_scale: f64,
    /// The step scale after T, when it differs from `step_scale`.
    #[serde(
        default,
        rename = "post_T_step_scale",
        skip_serializing_if = "Option::is_none"
    )]
    pub post_t_step_scale: Option<f64>,
    /// `given`, `chosen` (with `tries`: passes made, over all segments) or `unchosen`.
    #[serde(flatten)]
    pub choice: StepChoice,
    /// Whether the run's `overall_relative` is at most the tolerance; absent without an
    /// estimate.
    pub met: Option<bool>,
    /// Why the tolerance was not met, in words; absent when it was (or without an estimate).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
    /// With a scale per segment ([`Segments::Split`]): each segment's scale and estimate.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub segments: Vec<SegmentControl>,
}

/// One segment's line of `step_control.segments`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SegmentControl {
    /// `pre_T` or `post_T`.
    pub segment: String,
    /// Its step scale.
    pub step_scale: f64,
    /// The largest relative error estimated at its checkpoints (quantities that are not
    /// round-off-bound); absent without an estimate.
    pub relative: Option<f64>,
    /// Whether `relative` is at most the tolerance.
    pub met: Option<bool>,
}

impl StepControl {
    /// For a run of this scenario, before its estimate is known.
    pub fn of(scenario: &Scenario) -> Self {
        let solver: &Solver = &scenario.solver;
        let (pre, post) = (solver.step_scale, solver.post_t_step_scale);
        let segment = |name: &str, step_scale| SegmentControl {
            segment: name.into(),
            step_scale,
            relative: None,
            met: None,
        };
        let segments = match Segments::of(scenario) {
            Segments::One => Vec::new(),
            Segments::Split { .. } => vec![segment("pre_T", pre), segment("post_T", post)],
        };
        Self {
            tolerance: solver.tolerance,
            step_scale: pre,
            post_t_step_scale: (post != pre).then_some(post),
            choice: solver.step_choice,
            met: None,
            reason: solver.step_stop.map(|s| s.to_string()),
            segments,
        }
    }

    /// Records each segment's figure of the run's estimate (with one scale for the run there
    /// are no segments to record).
    pub fn judge_segments(&mut self, figures: Estimates) {
        if let [pre, post] = self.segments.as_mut_slice() {
            for (seg, relative) in [(pre, figures.pre_t), (post, figures.post_t)] {
                seg.relative = relative;
                seg.met = relative.map(|r| r <= self.tolerance);
            }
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

/// The estimate `now` of the segment after T, and the one `before` it on a larger scale there
/// and the same before T, as e = carried + own·scale^order: (carried, own) at `now` (an
/// estimate that did not fall is all carried); `None` when they do not fit that (it fell more
/// than the order says).
fn carried(before: Try, now: Try, order: u32) -> Option<(f64, f64)> {
    let r = (now.scale / before.scale).powi(order as i32);
    let own = ((before.estimate - now.estimate) * r / (1.0 - r)).max(0.0);
    let carried = now.estimate - own;
    (r < 1.0 && carried >= 0.0).then_some((carried, own))
}

/// Where the search of a run with a scale per segment is.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    /// The segment before T is searched on its own points; the scale after T waits.
    BeforeT,
    /// The scale before T is settled; the one after T is searched on its points.
    AfterT,
    /// The error after T is mostly carried from before T and above the tolerance by itself:
    /// the scale before T shrinks again, on the estimate after T, the one after T held.
    Carried,
}

/// The search for one segment's scale.
#[derive(Debug, Clone, Copy)]
struct Search {
    /// The first scale tried and the segment's steps on it.
    first: (f64, u64),
    scale: f64,
    /// The last try this segment was judged on.
    before: Option<Try>,
    /// Scales tried.
    tries: u32,
    /// Once the search ended: `None` when the tolerance is met (or there is no estimate),
    /// else why it stopped above it.
    ended: Option<Option<StepStop>>,
}

impl Search {
    fn new(first: (f64, u64)) -> Self {
        Self {
            first,
            scale: first.0,
            before: None,
            tries: 1,
            ended: None,
        }
    }

    /// The segment's next scale after a try that estimated `estimate` for it, or `None` when
    /// its search has ended (now or before).
    fn next(&mut self, estimate: Option<f64>, rule: (f64, u32)) -> Option<f64> {
        if self.ended.is_some() {
            return None;
        }
        let Some(estimate) = estimate else {
            self.ended = Some(None);
            return None;
        };
        let now = Try {
            scale: self.scale,
            estimate,
        };
        let next = after(self.before, now, rule, self.tries);
        self.before = Some(now);
        let next = next.and_then(|scale| self.within_budget(scale));
        next.map_err(|stop| self.ended = Some(stop)).ok()
    }

    /// `scale`, unless the segment's steps on it (which scale as 1/scale) would exceed
    /// [`BUDGET`]× its first try's.
    fn within_budget(&self, scale: f64) -> Result<f64, Option<StepStop>> {
        let (first, steps) = self.first;
        let about = (steps as f64 * first / scale).ceil();
        let budget = BUDGET.saturating_mul(steps);
        if about > budget as f64 {
            return Err(Some(StepStop::Budget {
                scale,
                steps: about as u64,
                budget,
            }));
        }
        Ok(scale)
    }

    /// [`Self::next`] for the segment after T, whose estimate is the error carried from
    /// before T plus its own. Where a shrink lowered it far less than the order predicts (the
    /// guard that would end the search), the two tries, at the same scale before T (this
    /// segment is judged only once that one is settled), tell the parts apart: the own part
    /// falls with the order, the carried one not. The next scale then aims the own part at
    /// what the carried one leaves of the tolerance; `Err(carried)` when the carried part alone
    /// exceeds it: no scale after T meets it, the segment before T must shrink.
    fn next_after_t(
        &mut self,
        estimate: Option<f64>,
        rule: (f64, u32),
    ) -> Result<Option<f64>, f64> {
        let (tolerance, order) = rule;
        if self.ended.is_some() {
            return Ok(None);
        }
        let before = self.before;
        let next = self.next(estimate, rule);
        let (Some(Some(StepStop::NotAsymptotic { .. })), Some(before), Some(estimate)) =
            (self.ended, before, estimate)
        else {
            return Ok(next);
        };
        let now = Try {
            scale: self.scale,
            estimate,
        };
        let Some((carried, own)) = carried(before, now, order) else {
            return Ok(next);
        };
        self.ended = None;
        if carried >= tolerance {
            return Err(carried);
        }
        if self.tries >= MAX_TRIES {
            self.ended = Some(Some(StepStop::Tries));
            return Ok(None);
        }
        let scale = next_scale(now.scale, own, tolerance - carried, order);
        Ok(self
            .within_budget(scale)
            .map_err(|stop| self.ended = Some(stop))
            .ok())
    }

    /// Opens the ended search of the segment before T again: its own points met the tolerance,
    /// but the error it carries past T, `carried` (relative, at the points after T), does not.
    /// Its next scale by the order rule on that figure, and from then on it is searched on the
    /// estimate after T ([`Phase::Carried`]).
    fn reopen(&mut self, carried: f64, rule: (f64, u32)) -> Option<f64> {
        // The carried figure is not comparable with the segment's own: no fall is judged.
        (self.ended, self.before) = (None, None);
        self.next(Some(carried), rule)
    }

    /// Moves the search to `scale` for the next try.
    fn take(&mut self, scale: f64) {
        self.scale = scale;
        self.tries += 1;
    }

    /// Why the search stopped above the tolerance, if it did.
    fn stop(&self) -> Option<StepStop> {
        self.ended.flatten()
    }
}

/// The try [`choose`] ended on: its scenario (with the scales, [`StepChoice`] and any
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

/// Where the search of [`choose`] is between tries: each segment's [`Search`], the phase, and
/// what bounds the whole grid.
#[derive(Debug, Clone)]
struct SearchState {
    segments: Segments,
    pre: Search,
    post: Search,
    phase: Phase,
    rule: (f64, u32),
    budget: u64,
    tries: u32,
}

impl SearchState {
    /// The search from the first try of `scenario`, whose grid is `clock`.
    fn new(scenario: &Scenario, clock: &Clock) -> Self {
        let solver = &scenario.solver;
        let segments = Segments::of(scenario);
        let steps = clock.steps() as u64;
        let first = solver.step_scale;
        let (pre, post) = match segments {
            Segments::One => (Search::new((first, steps)), Search::new((first, steps))),
            Segments::Split { .. } => {
                // The points up to T− are steps before T; the rest (but the jump) after it.
                let before = clock.t_minus_index() as u64;
                let after = steps.saturating_sub(before);
                (Search::new((first, before)), Search::new((first, after)))
            }
        };
        Self {
            segments,
            pre,
            post,
            phase: Phase::BeforeT,
            rule: (solver.tolerance, solver.scheme.order()),
            budget: BUDGET.saturating_mul(steps).min(solver.max_steps),
            tries: 1,
        }
    }

    /// After the try of `s` that estimated `estimates`: the next try's scenario and clock, or
    /// `Err` with why the search ends there (`None`: met, or no estimate).
    fn decide(
        &mut self,
        s: &Scenario,
        estimates: Option<Estimates>,
    ) -> Result<(Scenario, Clock), Option<StepStop>> {
        let (e_pre, e_post) = estimates.map_or((None, None), |e| (e.pre_t, e.post_t));
        let (pre, post, rule) = (&mut self.pre, &mut self.post, self.rule);
        let next = match self.segments {
            Segments::One => pre.next(e_pre, rule).map(|p| [Some(p), Some(p)]),
            Segments::Split { .. } => {
                let (p, q) = split_next((pre, post), &mut self.phase, [e_pre, e_post], rule);
                (p.is_some() || q.is_some()).then_some([p, q])
            }
        };
        let next = next.and_then(|[p, q]| {
            let scales = [p.unwrap_or(self.pre.scale), q.unwrap_or(self.post.scale)];
            let choice = StepChoice::Chosen {
                tries: self.tries + 1,
            };
            let next = whole_grid(s.with_step_scales(scales, choice), self.budget);
            for (search, changed) in [(&mut self.pre, p), (&mut self.post, q)] {
                match (&next, changed) {
                    (Ok(_), Some(scale)) => search.take(scale),
                    // The grid of both is beyond the budget: no segment gets smaller steps.
                    (Err(stop), Some(_)) => search.ended = Some(Some(*stop)),
                    (_, None) => {}
                }
            }
            next.ok()
        });
        match next {
            Some(next) => {
                self.tries += 1;
                Ok(next)
            }
            None => Err(self.pre.stop().or(self.post.stop())),
        }
    }
}

/// What the search will conclude from the estimate of the try under way, for that try's own
/// summary (written before [`choose`] sees the estimate): why the search stops above the
/// tolerance after it, if it does. The same decision [`choose`] then makes.
#[derive(Debug, Clone)]
pub struct Verdict {
    state: SearchState,
    scenario: Scenario,
}

impl Verdict {
    /// Why the search ends unmet after this try's `estimate`; `None` when it is met or another
    /// try follows.
    pub fn stop(&self, estimate: &ErrorEstimate) -> Option<StepStop> {
        let estimates = Estimates::of(estimate, self.state.segments);
        self.state
            .clone()
            .decide(&self.scenario, Some(estimates))
            .err()
            .flatten()
    }
}

/// Runs `attempt` on `scenario` (whose grid is `clock`) and, unless `solver.step_scale` was
/// given, on smaller scales while a segment's estimate (the second value it returns; `None`
/// when there is none, which ends the search) exceeds the tolerance, within the guards of the
/// module doc. Each try gets the [`Verdict`] its summary can state the search's end with
/// (`None` with a given scale).
pub fn choose<T, E>(
    scenario: &Scenario,
    clock: Clock,
    mut attempt: impl FnMut(&Scenario, &Clock, Option<Verdict>) -> Result<(T, Option<Estimates>), E>,
) -> Result<Chosen<T>, E> {
    if scenario.solver.step_choice == StepChoice::Given {
        let (outcome, _) = attempt(scenario, &clock, None)?;
        return Ok(Chosen {
            scenario: scenario.clone(),
            clock,
            outcome,
        });
    }
    let mut state = SearchState::new(scenario, &clock);
    let first = scenario.solver.step_scale;
    let mut s = scenario.with_step_scales([first; 2], StepChoice::Chosen { tries: 1 });
    let mut clock = clock;
    loop {
        let verdict = Verdict {
            state: state.clone(),
            scenario: s.clone(),
        };
        let (outcome, estimates) = attempt(&s, &clock, Some(verdict))?;
        match state.decide(&s, estimates) {
            Ok((next, next_clock)) => (s, clock) = (next, next_clock),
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

/// The next scales before and after T (`None`: unchanged) after a try that estimated
/// `[e_pre, e_post]` for them, in the search's `phase` (see [`Phase`]).
fn split_next(
    (pre, post): (&mut Search, &mut Search),
    phase: &mut Phase,
    [e_pre, e_post]: [Option<f64>; 2],
    rule: (f64, u32),
) -> (Option<f64>, Option<f64>) {
    if *phase == Phase::Carried {
        return (pre.next(e_post, rule), None);
    }
    let p = pre.next(e_pre, rule);
    if pre.ended.is_none() {
        return (p, None);
    }
    *phase = Phase::AfterT;
    match post.next_after_t(e_post, rule) {
        Ok(q) => (p, q),
        Err(carried) => {
            *phase = Phase::Carried;
            (pre.reopen(carried, rule), None)
        }
    }
}

/// `next` with its clock when its whole grid is within `budget` steps (16× the first try's, at
/// most `solver.max_steps`), else the stop that says why not.
fn whole_grid(next: Scenario, budget: u64) -> Result<(Scenario, Clock), StepStop> {
    let scale = next.solver.step_scale.min(next.solver.post_t_step_scale);
    let stop = |steps: u64| StepStop::Budget {
        scale,
        steps,
        budget,
    };
    match Clock::new(&next) {
        Ok(clock) if clock.steps() as u64 <= budget => Ok((next, clock)),
        Ok(clock) => Err(stop(clock.steps() as u64)),
        Err(ClockError::TooManySteps { estimate, .. }) => Err(stop(estimate)),
        Err(_) => Err(stop(next.solver.max_steps.saturating_add(1))),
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

    /// The asymptotic paper example: one scale for the whole run.
    fn one_segment() -> Scenario {
        let mut f: crate::scenario::ScenarioFile =
            toml::from_str(crate::scenario::PAPER_EXAMPLE).unwrap();
        f.protocol.kind = ProtocolKind::Asymptotic;
        let s = Scenario::from_file(f).unwrap();
        assert_eq!(Segments::of(&s), Segments::One);
        s
    }

    /// `scenario`, its scale unchosen, and the fake try `estimate([pre, post])` made on it
    /// (the scales before and after T to the estimates there): the scales tried and where the
    /// search ended.
    fn search_on(
        s: &Scenario,
        estimate: impl Fn([f64; 2]) -> [f64; 2],
    ) -> (Vec<[f64; 2]>, Chosen<()>) {
        assert_eq!(s.solver.step_choice, StepChoice::Unchosen);
        let clock = Clock::new(s).unwrap();
        let mut tried = Vec::new();
        let chosen = choose(s, clock, |s, c, _| {
            assert_eq!(c.steps(), Clock::new(s).unwrap().steps());
            let scales = [s.solver.step_scale, s.solver.post_t_step_scale];
            tried.push(scales);
            let [pre_t, post_t] = estimate(scales).map(Some);
            Ok::<_, ()>(((), Some(Estimates { pre_t, post_t })))
        })
        .unwrap();
        (tried, chosen)
    }

    /// [`search_on`] a run of one segment, whose estimate `estimate(scale)` is both figures.
    fn search(estimate: impl Fn(f64) -> f64) -> (Vec<f64>, Chosen<()>) {
        let (tried, chosen) = search_on(&one_segment(), |[pre, post]| {
            assert_eq!(pre, post, "one scale for the run");
            [estimate(pre); 2]
        });
        (tried.into_iter().map(|[pre, _]| pre).collect(), chosen)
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
        let mut c = StepControl::of(&chosen.scenario);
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
        let first = Clock::new(&one_segment()).unwrap().steps() as u64;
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

    /// The paper example: a scale before T and one after it.
    fn split() -> Scenario {
        let s = Scenario::paper_example().unwrap();
        assert_eq!(Segments::of(&s), Segments::Split { t_star: 3.0 });
        s
    }

    /// The segment after T needs smaller steps, the one before T none: only the scale after T
    /// shrinks (by the order rule on its own estimate), and the resolved file states both.
    #[test]
    fn only_the_segment_that_misses_the_tolerance_shrinks() {
        let s = split();
        let (tried, chosen) = search_on(&s, |[pre, post]| {
            [3e-9 * pre.powi(4), 1e-7 * post.powi(4) + 1e-9 * pre.powi(4)]
        });
        assert_eq!(tried.len(), 2, "{tried:?}");
        assert_eq!(tried[1][0], 1.0, "{tried:?}");
        let want = 0.8 * (1e-8f64 / 1.01e-7).powf(0.25);
        assert!((tried[1][1] - want).abs() < 1e-12, "{tried:?}");
        let solver = &chosen.scenario.solver;
        assert_eq!(
            (solver.step_scale, solver.post_t_step_scale),
            (1.0, tried[1][1])
        );
        assert_eq!(solver.step_choice, StepChoice::Chosen { tries: 2 });
        assert_eq!(solver.step_stop, None);
        let resolved = &chosen.scenario.resolved.solver;
        assert_eq!(resolved.step_scale, Some(1.0));
        assert_eq!(resolved.post_t_step_scale, Some(tried[1][1]));
        // Fewer steps after T than one scale for both would have taken, as many before T.
        let one = s.with_step_scale(tried[1][1], StepChoice::Chosen { tries: 2 });
        let one = Clock::new(&one).unwrap();
        assert_eq!(
            chosen.clock.t_minus_index(),
            Clock::new(&s).unwrap().t_minus_index()
        );
        assert!(chosen.clock.steps() < one.steps());
    }

    /// The error after T is all carried from before T: the scale before T shrinks, and the
    /// one after T waits for that try, then meets the tolerance on its first scale.
    #[test]
    fn the_segment_after_t_waits_for_the_one_before() {
        let (tried, chosen) = search_on(&split(), |[pre, _]| {
            [1e-7 * pre.powi(4), 2e-7 * pre.powi(4)]
        });
        assert_eq!(tried.len(), 2, "{tried:?}");
        assert!((0.4..0.5).contains(&tried[1][0]), "{tried:?}");
        assert_eq!(tried[1][1], 1.0, "{tried:?}");
        assert_eq!(chosen.scenario.solver.step_stop, None);
        assert_eq!(chosen.scenario.resolved.solver.post_t_step_scale, Some(1.0));
    }

    /// Each segment has its own guards: before T an estimate that does not fall stops its
    /// search after one shrink; the segment after T is then judged on its own and meets the
    /// tolerance; the run says why the one before T stopped.
    #[test]
    fn each_segment_has_its_own_guards() {
        let (tried, chosen) = search_on(&split(), |_| [1e-4, 1e-9]);
        assert_eq!(tried, [[1.0, 1.0], [0.1, 1.0]]);
        assert!(matches!(
            chosen.scenario.solver.step_stop,
            Some(StepStop::NotAsymptotic { .. })
        ));
        // After T from far above the tolerance: no try beyond 16× that segment's first steps.
        let s = split();
        let first = Clock::new(&s).unwrap();
        let post_steps = (first.steps() - first.t_minus_index()) as u64;
        let (tried, chosen) = search_on(&s, |[_, post]| [1e-9, 1e3 * post.powi(4)]);
        assert_eq!(tried, [[1.0, 1.0], [1.0, 0.1]]);
        match chosen.scenario.solver.step_stop {
            Some(StepStop::Budget { scale, budget, .. }) => {
                assert!((scale - 0.01).abs() < 1e-12, "{scale}");
                assert_eq!(budget, BUDGET * post_steps);
            }
            other => panic!("{other:?}"),
        }
        assert_eq!(chosen.scenario.solver.post_t_step_scale, 0.1);
    }

    /// Most of the error after T is carried from before T: a shrink after T lowers it far less
    /// than the order predicts (the guard would stop there, above the tolerance), but the two
    /// tries, at the same scale before T, tell the parts apart, and the next scale aims the own
    /// part at what the carried one leaves: the tolerance is met.
    #[test]
    fn the_error_carried_past_t_is_told_from_the_own() {
        let p1 = 0.8 * 0.1f64.powf(0.25);
        let (tried, chosen) = search_on(&split(), |[pre, post]| {
            [
                1e-7 * pre.powi(4),
                9.5e-9 * (pre / p1).powi(4) + 3e-9 * post.powi(4),
            ]
        });
        assert_eq!(tried.len(), 4, "{tried:?}");
        assert!(tried[1..].iter().all(|t| t[0] == tried[1][0]), "{tried:?}");
        assert!((tried[1][0] - p1).abs() < 1e-12, "{tried:?}");
        let (s2, s3) = (tried[2][1], tried[3][1]);
        // The own part at s2, 3e-9·s2⁴, aimed at 0.5e-9 with the safety factor.
        let want = s2 * 0.8 * (0.5e-9 / (3e-9 * s2.powi(4))).powf(0.25);
        assert!((s3 - want).abs() < 1e-6, "{tried:?}, want {want}");
        assert_eq!(chosen.scenario.solver.step_stop, None);
        let e = 9.5e-9 + 3e-9 * s3.powi(4);
        assert!(e <= 1e-8, "{e:e}");
    }

    /// The error carried past T alone exceeds the tolerance: no scale after T meets it, so
    /// the scale before T shrinks again (its own points met it) by the order rule on that part.
    #[test]
    fn too_much_carried_past_t_shrinks_the_segment_before() {
        let (tried, chosen) = search_on(&split(), |[pre, post]| {
            [1e-9 * pre.powi(4), 2e-8 * pre.powi(4) + 1e-8 * post.powi(4)]
        });
        assert_eq!(tried.len(), 3, "{tried:?}");
        assert_eq!(tried[1][0], 1.0, "{tried:?}");
        let s1 = tried[1][1];
        assert!(
            (s1 - 0.8 * (1.0f64 / 3.0).powf(0.25)).abs() < 1e-12,
            "{tried:?}"
        );
        let back = next_scale(1.0, 2e-8, 1e-8, 4);
        assert!((tried[2][0] - back).abs() < 1e-6, "{tried:?}, want {back}");
        assert_eq!(tried[2][1], s1, "{tried:?}");
        assert_eq!(chosen.scenario.solver.step_stop, None);
    }

    /// An error after T that does not fall at all with the steps after T (the run after T
    /// amplifies what it inherits: the paper's f to t = 30) is all carried: the scale before T
    /// shrinks, on the estimate after T, until that meets the tolerance.
    #[test]
    fn an_error_after_t_that_does_not_fall_is_carried() {
        let (tried, chosen) = search_on(&split(), |[pre, _]| {
            [5e-9 * pre.powi(4), 6e-8 * pre.powi(4)]
        });
        // Before T met at once; after T a shrink that changes nothing; then before T shrinks
        // by the order rule on the estimate after T, which that meets.
        assert_eq!(tried.len(), 3, "{tried:?}");
        assert_eq!(tried[1][0], 1.0, "{tried:?}");
        let s1 = tried[1][1];
        assert!(s1 < 1.0 && tried[2][1] == s1, "{tried:?}");
        let back = next_scale(1.0, 6e-8, 1e-8, 4);
        assert!((tried[2][0] - back).abs() < 1e-12, "{tried:?}, want {back}");
        assert!(6e-8 * back.powi(4) <= 1e-8, "{tried:?}");
        assert_eq!(chosen.scenario.solver.step_stop, None);
    }
}
