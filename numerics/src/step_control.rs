//! `solver.tolerance`: the step scales of a run whose `solver.step_scale` is not given
//! (docs/model.md §8, "Tolerance"). One rule, [`choose`], for every command: try the scales,
//! read the error estimate (module `crate::results::estimate`) of each segment of the clock,
//! and while a segment's exceeds the tolerance shrink that segment's scale by the scheme-order
//! rule 0.9·(tol/est)^(1/p) (bounded per try) and try again, at most [`MAX_TRIES`] scales a
//! segment.
//!
//! The segments ([`Segments`]): the prescribed protocol with `after_T = "hold_k1"` has one
//! before T (its checkpoints up to t0 + T judge it; the start ramps at t0 and at the onsets in
//! it scale with it) and one after T (the later checkpoints and t_end). The points after T
//! carry the error made before T as well as their own, and one try cannot tell the two apart:
//! the search takes an estimate after T above the tolerance as carried first (the scale before
//! T shrinks, the one after T is kept), and from two tries on which the scales changed
//! differently it tells the parts apart and takes the cheapest pair of scales predicted to meet
//! the tolerance (`split_next`); where that prediction fails badly, both scales shrink alike. Every other run (the asymptotic protocol, repeated windows, a
//! run ending at T, checkpoints on one side of T only) has one scale, judged by
//! `overall_relative`.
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
//! so all three end on the same scales. Each try's scales, steps and estimates are logged at
//! debug level (`RUST_LOG=ptbc_numerics=debug`).

use crate::clock::{Clock, ClockError};
use crate::results::ErrorEstimate;
use crate::scenario::{ProtocolKind, Scenario, Solver, StepChoice, StepStop};
use serde::{Deserialize, Serialize};

/// Scales a segment tries at most: the first and three smaller ones.
pub const MAX_TRIES: u32 = 4;

/// No segment is tried on more than this many times its first try's steps.
pub const BUDGET: u64 = 16;

/// Aim below the tolerance by this factor of the step, so that a try usually suffices.
const SAFETY: f64 = 0.9;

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
    let fell = |b: Try| fell_too_little(b.scale / now.scale, b.estimate, now.estimate, order);
    if let Some(stop) = before.and_then(fell) {
        return Err(Some(stop));
    }
    if tries >= MAX_TRIES {
        return Err(Some(StepStop::Tries));
    }
    Ok(next_scale(now.scale, now.estimate, tolerance, order))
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
    /// its search has ended (now or before): the search of a run with one scale.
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

/// Where the search of [`choose`] is between tries: each segment's [`Search`], the last try of
/// a run with a scale per segment, and what bounds the whole grid.
#[derive(Debug, Clone)]
struct SearchState {
    segments: Segments,
    pre: Search,
    post: Search,
    split: SplitState,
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
            split: SplitState::default(),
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
            Segments::Split { .. } => match (e_pre, e_post) {
                (Some(e), Some(f)) => Some(split_next((pre, post), &mut self.split, [e, f], rule)?),
                _ => None,
            },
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

/// A try's outcome as the search reads it: its error estimate, `None` when it has none (a try
/// that did not complete, or a coarse pass that could not be made).
pub trait Estimated {
    /// The try's error estimate.
    fn estimate(&self) -> Option<&ErrorEstimate>;
}

/// An estimating pass alone (`ptbc run`'s tries: `crate::simulate::estimate`).
impl Estimated for Option<ErrorEstimate> {
    fn estimate(&self) -> Option<&ErrorEstimate> {
        self.as_ref()
    }
}

/// Runs `attempt` on `scenario` (whose grid is `clock`) and, unless `solver.step_scale` was
/// given, on smaller scales while a segment's estimate (of the try's [`Estimated`] outcome)
/// exceeds the tolerance, within the guards of the module doc; a try without an estimate ends
/// the search. Each try gets the [`Verdict`] its summary can state the search's end with
/// (`None` with a given scale).
pub fn choose<T: Estimated, E>(
    scenario: &Scenario,
    clock: Clock,
    mut attempt: impl FnMut(&Scenario, &Clock, Option<Verdict>) -> Result<T, E>,
) -> Result<Chosen<T>, E> {
    let segments = Segments::of(scenario);
    choose_by(scenario, clock, |s, c, verdict| {
        let outcome = attempt(s, c, verdict)?;
        let estimates = outcome.estimate().map(|e| Estimates::of(e, segments));
        Ok((outcome, estimates))
    })
}

/// [`choose`] on each try's figures per segment (the second value `attempt` returns).
fn choose_by<T, E>(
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
        tracing::debug!(
            tries = state.tries,
            step_scale = s.solver.step_scale,
            post_t_step_scale = s.solver.post_t_step_scale,
            steps = clock.steps(),
            pre_t = ?estimates.and_then(|e| e.pre_t),
            post_t = ?estimates.and_then(|e| e.post_t),
            "step control: a try"
        );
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

/// One try of a run with a scale per segment: its scales and estimates before and after T.
#[derive(Debug, Clone, Copy)]
struct SplitTry {
    pre: Try,
    post: Try,
}

/// The shrink factor of the order rule for an estimate `e` above the tolerance.
fn factor(e: f64, (tolerance, order): (f64, u32)) -> f64 {
    next_scale(1.0, e, tolerance, order)
}

/// Whether a shrink by `ratio` (old scale / new, > 1) lowered an estimate from `before` to
/// `now` by less than the square root of what the order predicts: the estimate is not in the
/// asymptotic range, and the rule is not trusted with another shrink.
fn fell_too_little(ratio: f64, before: f64, now: f64, order: u32) -> Option<StepStop> {
    let predicted = ratio.powi(order as i32);
    let fell = before / now;
    (ratio > 1.0 && fell < predicted.powf(ASYMPTOTIC_POWER)).then_some(StepStop::NotAsymptotic {
        shrink: ratio,
        fell,
        predicted,
    })
}

/// The estimate after T of a try as the search models it: the error carried over from T−
/// (falls as the scale before T to the order) plus the segment's own (as the scale after T).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Parts {
    carried: f64,
    own: f64,
}

impl Parts {
    /// The parts of `now`'s estimate after T that fit it and `last`'s, or `None` when the two
    /// tries cannot tell them apart (both scales changed alike). A part the two tries make
    /// negative (not the model's: round-off, or one part far outside the asymptotic range) is
    /// taken as zero.
    fn of(last: SplitTry, now: SplitTry, order: u32) -> Option<Self> {
        let fall = |l: Try, n: Try| (l.scale / n.scale).powi(order as i32);
        let (u, v) = (fall(last.pre, now.pre), fall(last.post, now.post));
        if (u / v - 1.0).abs() < 0.1 {
            return None;
        }
        let (f0, f) = (last.post.estimate, now.post.estimate);
        let carried = ((f0 - v * f) / (u - v)).clamp(0.0, f);
        Some(Self {
            carried,
            own: f - carried,
        })
    }

    /// The estimate after T once the scales shrink by `x` before T and `y` after it.
    fn at(&self, x: f64, y: f64, order: u32) -> f64 {
        let p = order as i32;
        self.carried * x.powi(p) + self.own * y.powi(p)
    }
}

/// What one segment may do on the next try: shrink (within its guards) or not.
fn free(search: &Search) -> bool {
    search.ended.is_none() && search.tries < MAX_TRIES
}

/// The cheapest shrinks `(x, y)` (≤ 1; 1: unchanged) of the scales before and after T whose
/// predicted estimates meet the aim (the tolerance times the safety factor to the order), the
/// cost the steps of both segments (`costs`, on the current scales; a segment's steps scale as
/// 1/scale). `e`: the estimate before T; a segment that is not free keeps its scale. When no
/// shrink within the bound of one try meets the aim, the largest allowed ones.
fn cheapest(
    parts: Parts,
    e: f64,
    [pre_free, post_free]: [bool; 2],
    costs: [f64; 2],
    (tolerance, order): (f64, u32),
) -> (f64, f64) {
    let aim = tolerance * SAFETY.powi(order as i32);
    let root = |v: f64| v.powf(1.0 / f64::from(order));
    // The estimate before T bounds x (within one try's shrink) while that segment may shrink.
    let x_most = if e > tolerance && pre_free {
        root(aim / e).clamp(MAX_SHRINK, 1.0)
    } else {
        1.0
    };
    // The shrinks of one try are bounded by MAX_SHRINK: scan x in that range (and its bound).
    let xs = (0..=240)
        .map(|k| MAX_SHRINK.powf(f64::from(k) / 240.0))
        .chain([x_most])
        .filter(|&x| x <= x_most && x >= MAX_SHRINK && (pre_free || x == 1.0));
    let mut best: Option<(f64, f64, f64)> = None;
    for x in xs {
        let left = aim - parts.carried * x.powi(order as i32);
        let y = match (left > 0.0, parts.own > 0.0) {
            (true, true) => root(left / parts.own).min(1.0),
            (true, false) => 1.0,
            (false, _) => continue,
        };
        if y < MAX_SHRINK || (!post_free && y < 1.0) {
            continue;
        }
        let cost = costs[0] / x + costs[1] / y;
        if best.is_none_or(|(c, _, _)| cost < c) {
            best = Some((cost, x, y));
        }
    }
    let most = |free: bool, part: f64| if free && part > 0.0 { MAX_SHRINK } else { 1.0 };
    best.map_or(
        (
            most(pre_free, parts.carried.max(e - tolerance)),
            most(post_free, parts.own),
        ),
        |(_, x, y)| (x, y),
    )
}

/// The search of a run with a scale per segment between tries: the last try, and what the
/// error after T was predicted to be on the next one (when the parts of it were known).
#[derive(Debug, Clone, Copy, Default)]
struct SplitState {
    last: Option<SplitTry>,
    predicted: Option<f64>,
    /// The parts' prediction failed (the estimate after T fell far less than they said: it is
    /// a largest value over points, and the largest one can move): from then on both scales
    /// shrink alike by the rule, which lowers the estimate whatever its parts are. Why it
    /// failed, the stop to report when no such shrink can be made.
    distrust: Option<StepStop>,
}

/// The next scales before and after T (`None`: unchanged) after a try that estimated `[e, f]`
/// for them, or why the search ends (`Err(None)`: both segments meet the tolerance).
///
/// The error after T is the one carried over from T− plus the segment's own; the carried part
/// falls with the scale before T, the own with the scale after it, and one try cannot tell
/// them apart. The search first takes it as carried (the run after T inherits the state at T,
/// and the steps before T are the finer ones): the scale before T shrinks by the larger of the
/// order rule's shrinks for the two estimates and the one after T is kept. Two tries on which
/// the two scales changed differently give the parts ([`Parts::of`]); the next scales are then
/// the cheapest pair predicted to meet the tolerance ([`cheapest`]). Guards: a shrink before T
/// that lowered its estimate too little stops that segment; an estimate after T that fell less
/// than the square root of what its parts predicted stops the one after T; each segment's
/// tries and budget. A stopped segment keeps its scale; the other one still may shrink.
fn split_next(
    (pre, post): (&mut Search, &mut Search),
    state: &mut SplitState,
    [e, f]: [f64; 2],
    rule: (f64, u32),
) -> Result<[Option<f64>; 2], Option<StepStop>> {
    let tolerance = rule.0;
    let at = |search: &Search, estimate| Try {
        scale: search.scale,
        estimate,
    };
    let now = SplitTry {
        pre: at(pre, e),
        post: at(post, f),
    };
    let (last, predicted) = (state.last.replace(now), state.predicted.take());
    if e <= tolerance && f <= tolerance {
        return Err(None);
    }
    if let Some(last) = last {
        let model = (predicted, &mut state.distrust);
        judge_falls((pre, post), (last, now), model, rule);
    }
    let parts = last
        .and_then(|l| Parts::of(l, now, rule.1))
        .filter(|_| state.distrust.is_none());
    let (x, y) = shrinks((pre, post), parts, now, (state.distrust.is_some(), rule));
    if parts.is_some() && f > tolerance && post.ended.is_none() {
        state.predicted = parts.map(|p| p.at(x, y, rule.1));
    }
    let pre_next = shrink(pre, x);
    // The scale before T could not take the error after T: the one after T tries.
    let refused = pre_next.is_none() && x < 1.0;
    let y = if refused && y >= 1.0 && f > tolerance && post.ended.is_none() {
        factor(f, rule)
    } else {
        y
    };
    let next = [pre_next, shrink(post, y)];
    if next.iter().any(Option::is_some) {
        return Ok(next);
    }
    // The stop of the segment that misses the tolerance first (after T: why its parts were
    // not trusted, when that is why no shrink was left to make).
    let post_stop = state.distrust.or(post.stop());
    Err(if e > tolerance {
        pre.stop().or(post_stop)
    } else {
        post_stop.or(pre.stop())
    })
}

/// The guards of a run with a scale per segment, from the fall of the estimates since the
/// `last` try: before T, a shrink that lowered the estimate there by less than the square root
/// of the order's prediction stops that segment; after T, an estimate that fell by less than
/// the square root of what its parts `predicted` (when they were known) is no longer trusted
/// to them (`distrust`), and once it is not, one that fell by less than the square root of
/// what the smaller of the two alike shrinks predicts stops that segment.
fn judge_falls(
    (pre, post): (&mut Search, &mut Search),
    (last, now): (SplitTry, SplitTry),
    (predicted, distrust): (Option<f64>, &mut Option<StepStop>),
    (tolerance, order): (f64, u32),
) {
    let shrink = last.pre.scale / now.pre.scale;
    let (e, f) = (now.pre.estimate, now.post.estimate);
    if e > tolerance && pre.ended.is_none() {
        pre.ended = fell_too_little(shrink, last.pre.estimate, e, order).map(Some);
    }
    if f <= tolerance || post.ended.is_some() {
        return;
    }
    if distrust.is_some() {
        // Both shrank alike: the rule's own check, on the smaller of the two shrinks.
        let least = shrink.min(last.post.scale / now.post.scale);
        post.ended = fell_too_little(least, last.post.estimate, f, order).map(Some);
    } else if let Some(predicted) = predicted {
        let fell = last.post.estimate / f;
        let predicted = last.post.estimate / predicted;
        if fell < predicted.powf(ASYMPTOTIC_POWER) {
            *distrust = Some(StepStop::NotAsymptotic {
                shrink: shrink.max(last.post.scale / now.post.scale),
                fell,
                predicted,
            });
        }
    }
}

/// The shrinks `(x, y)` (1: unchanged) of the scales before and after T after the try `now`:
/// with the parts of the error after T known (and it above the tolerance), the cheapest pair
/// predicted to meet the tolerance; else that error taken as carried: the scale before T by
/// the larger of the rule's shrinks for both estimates (the one after T, if the one before T
/// may not shrink); `alike` (the parts were not trusted): the one after T too, by the rule on
/// its estimate.
fn shrinks(
    (pre, post): (&Search, &Search),
    parts: Option<Parts>,
    now: SplitTry,
    (alike, rule): (bool, (f64, u32)),
) -> (f64, f64) {
    let tolerance = rule.0;
    let (e, f) = (now.pre.estimate, now.post.estimate);
    let frees = [free(pre), free(post)];
    match parts {
        Some(parts) if f > tolerance && post.ended.is_none() => {
            let steps = |s: &Search| s.first.1 as f64 * s.first.0 / s.scale;
            cheapest(parts, e, frees, [steps(pre), steps(post)], rule)
        }
        _ => {
            let by_rule = |e: f64| (e > tolerance).then(|| factor(e, rule));
            let after_t = by_rule(f).filter(|_| post.ended.is_none());
            let x = [by_rule(e), after_t].into_iter().flatten().reduce(f64::min);
            match (frees[0], alike) {
                (true, false) => (x.unwrap_or(1.0), 1.0),
                (true, true) => (x.unwrap_or(1.0), after_t.unwrap_or(1.0)),
                (false, _) => (1.0, after_t.unwrap_or(1.0)),
            }
        }
    }
}

/// The segment's next scale after a shrink by `factor` (`None` for none, or when its guards
/// forbid it: then its stop is recorded).
fn shrink(search: &mut Search, factor: f64) -> Option<f64> {
    if factor >= 1.0 {
        return None;
    }
    if !free(search) {
        search.ended.get_or_insert(Some(StepStop::Tries));
        return None;
    }
    let scale = search.scale * factor;
    search
        .within_budget(scale)
        .map_err(|stop| search.ended = Some(stop))
        .ok()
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
        assert!((s - 0.45).abs() < 1e-12, "{s}");
        assert!((0.89..0.9).contains(&next_scale(1.0, 1.01e-8, 1e-8, 4)));
        assert_eq!(next_scale(1.0, 1.0, 1e-8, 4), 0.1);
        assert!((next_scale(1.0, 4e-8, 1e-8, 1) - 0.225).abs() < 1e-12);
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
        let chosen = choose_by(s, clock, |s, c, _| {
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
        assert!((0.5..0.9).contains(&tried[1]), "{tried:?}");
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

    /// The segment before T needs smaller steps, the one after T none: only the scale before T
    /// shrinks (by the order rule on its own estimate; the error after T falls with it), and
    /// the resolved file states both.
    #[test]
    fn only_the_segment_that_misses_the_tolerance_shrinks() {
        let s = split();
        let (tried, chosen) = search_on(&s, |[pre, post]| {
            [3e-8 * pre.powi(4), 1e-9 * post.powi(4) + 5e-9 * pre.powi(4)]
        });
        assert_eq!(tried.len(), 2, "{tried:?}");
        assert_eq!(tried[1][0], next_scale(1.0, 3e-8, 1e-8, 4), "{tried:?}");
        assert_eq!(tried[1][1], 1.0, "{tried:?}");
        let solver = &chosen.scenario.solver;
        assert_eq!(
            (solver.step_scale, solver.post_t_step_scale),
            (tried[1][0], 1.0)
        );
        assert_eq!(solver.step_choice, StepChoice::Chosen { tries: 2 });
        assert_eq!(solver.step_stop, None);
        let resolved = &chosen.scenario.resolved.solver;
        assert_eq!(resolved.step_scale, Some(tried[1][0]));
        assert_eq!(resolved.post_t_step_scale, Some(1.0));
        // Fewer steps after T than one scale for both would have taken, as many before T.
        let one = s.with_step_scale(tried[1][0], StepChoice::Chosen { tries: 2 });
        let one = Clock::new(&one).unwrap();
        assert_eq!(chosen.clock.t_minus_index(), one.t_minus_index());
        assert!(chosen.clock.steps() < one.steps());
    }

    /// The shrink after T the two tries' parts of the estimate there ask for: the own part
    /// `own` (at the current scales) aimed at what the carried part `carried` leaves of the aim.
    fn own_shrink(carried: f64, own: f64) -> f64 {
        ((0.9f64.powi(4) * 1e-8 - carried) / own).powf(0.25)
    }

    /// An estimate after T above the tolerance is first taken as carried over from before T:
    /// the scale before T shrinks by the rule on it, the one after T is kept. Where that barely
    /// lowers it (here it is nearly all the segment's own), the two tries tell the parts apart,
    /// and the next try shrinks the scale after T alone, aiming its own part at what the
    /// carried one leaves: the tolerance is met.
    #[test]
    fn an_error_after_t_of_its_own_is_told_from_the_carried_one() {
        let (tried, chosen) = search_on(&split(), |[pre, post]| {
            [3e-9 * pre.powi(4), 1e-7 * post.powi(4) + 1e-9 * pre.powi(4)]
        });
        let x = next_scale(1.0, 1.01e-7, 1e-8, 4);
        assert_parts_told_apart(&tried, x, (1e-9 * x.powi(4), 1e-7));
        assert_eq!(chosen.scenario.solver.step_stop, None);
    }

    /// `tried` took the error after T as carried first (the scale before T shrank to `x`, the
    /// one after T kept), then shrank the scale after T alone, aiming the own part `own` at what
    /// the carried part `carried` leaves of the aim: three tries.
    fn assert_parts_told_apart(tried: &[[f64; 2]], x: f64, (carried, own): (f64, f64)) {
        assert_eq!(tried.len(), 3, "{tried:?}");
        assert_eq!(tried[..2], [[1.0, 1.0], [x, 1.0]], "{tried:?}");
        assert_eq!(tried[2][0], x, "{tried:?}");
        let y = own_shrink(carried, own);
        assert!((tried[2][1] - y).abs() < 1e-9, "{tried:?}, want {y}");
    }

    /// Both estimates above the tolerance, the one after T (carried over from before T) the
    /// larger: the scale before T shrinks by the larger of the two rules, the one after T is
    /// kept, and one more try meets the tolerance on both sides.
    #[test]
    fn the_scale_before_t_takes_the_larger_shrink() {
        let (tried, chosen) = search_on(&split(), |[pre, _]| {
            [1e-7 * pre.powi(4), 2e-7 * pre.powi(4)]
        });
        let want = next_scale(1.0, 2e-7, 1e-8, 4);
        assert_eq!(tried, [[1.0, 1.0], [want, 1.0]]);
        assert_eq!(chosen.scenario.solver.step_stop, None);
        // The estimate before T the larger, the one after T its own: the segment after T
        // waits for the try that tells its parts apart, then shrinks alone.
        let (tried, chosen) = search_on(&split(), |[pre, post]| {
            [2e-7 * pre.powi(4), 5e-8 * post.powi(4) + 5e-9 * pre.powi(4)]
        });
        let x = next_scale(1.0, 2e-7, 1e-8, 4);
        assert_parts_told_apart(&tried, x, (5e-9 * x.powi(4), 5e-8));
        assert_eq!(chosen.scenario.solver.step_stop, None);
    }

    /// Each segment has its own guards: before T an estimate that does not fall stops its
    /// search after one shrink; the segment after T meets the tolerance; the run says why the
    /// one before T stopped.
    #[test]
    fn each_segment_has_its_own_guards() {
        let (tried, chosen) = search_on(&split(), |_| [1e-4, 1e-9]);
        assert_eq!(tried, [[1.0, 1.0], [0.1, 1.0]]);
        assert!(matches!(
            chosen.scenario.solver.step_stop,
            Some(StepStop::NotAsymptotic { .. })
        ));
        // After T from far above the tolerance, all of it its own: taken as carried first,
        // then the scale after T shrinks as far as a try may, and no try is made beyond 16×
        // that segment's first steps.
        let s = split();
        let first = Clock::new(&s).unwrap();
        let post_steps = (first.steps() - first.t_minus_index()) as u64;
        let (tried, chosen) = search_on(&s, |[_, post]| [1e-9, 1e3 * post.powi(4)]);
        assert_eq!(tried, [[1.0, 1.0], [0.1, 1.0], [0.1, 0.1]]);
        match chosen.scenario.solver.step_stop {
            Some(StepStop::Budget { scale, budget, .. }) => {
                assert!((scale - 0.01).abs() < 1e-12, "{scale}");
                assert_eq!(budget, BUDGET * post_steps);
            }
            other => panic!("{other:?}"),
        }
        assert_eq!(chosen.scenario.solver.post_t_step_scale, 0.1);
    }

    /// An estimate after T that falls with neither scale is out of reach of both: the search
    /// stops once a shrink after T lowered it far less than its parts predicted, and says so.
    #[test]
    fn an_error_after_t_that_does_not_fall_stops_the_search() {
        let (tried, chosen) = search_on(&split(), |[pre, _]| [1e-9 * pre.powi(4), 1e-4]);
        assert_eq!(tried, [[1.0, 1.0], [0.1, 1.0], [0.1, 0.1]]);
        match chosen.scenario.solver.step_stop {
            Some(StepStop::NotAsymptotic { fell, .. }) => assert_eq!(fell, 1.0),
            other => panic!("{other:?}"),
        }
    }

    /// A segment before T stopped by its guard no longer shrinks; the one after T still does,
    /// on its own part of the estimate there, and meets the tolerance.
    #[test]
    fn the_segment_after_t_shrinks_when_the_one_before_is_stopped() {
        let (tried, chosen) = search_on(&split(), |[_, post]| [1e-4, 1e-6 * post.powi(4)]);
        assert_eq!(tried.len(), 3, "{tried:?}");
        assert_eq!(tried[..2], [[1.0, 1.0], [0.1, 1.0]], "{tried:?}");
        let y = own_shrink(0.0, 1e-6);
        assert_eq!(tried[2][0], 0.1, "{tried:?}");
        assert!((tried[2][1] - y).abs() < 1e-9, "{tried:?}, want {y}");
        // The run says why the segment before T is above the tolerance.
        assert!(matches!(
            chosen.scenario.solver.step_stop,
            Some(StepStop::NotAsymptotic { .. })
        ));
    }

    /// The cheapest pair of shrinks meets the aim, shrinks only the segment a part is in, and
    /// among pairs that meet the aim costs least.
    #[test]
    fn the_cheapest_pair_meets_the_aim() {
        let rule = (1e-8, 4);
        let aim = 1e-8 * 0.9f64.powi(4);
        let own = Parts {
            carried: 0.0,
            own: 1e-7,
        };
        let (x, y) = cheapest(own, 0.0, [true, true], [3.0, 1.0], rule);
        assert_eq!(x, 1.0);
        assert!((y - (aim / 1e-7).powf(0.25)).abs() < 1e-12, "{y}");
        let carried = Parts {
            carried: 1e-7,
            own: 0.0,
        };
        let (x, y) = cheapest(carried, 0.0, [true, true], [3.0, 1.0], rule);
        assert_eq!(y, 1.0);
        assert!((x - (aim / 1e-7).powf(0.25)).abs() < 1e-2, "{x}");
        assert!(carried.at(x, y, 4) <= aim * (1.0 + 1e-12));
        // Both parts: the pair meets the aim and no pair of a finer scan that meets it is
        // cheaper than it by more than the scan's resolution.
        let both = Parts {
            carried: 4e-8,
            own: 6e-8,
        };
        let (x, y) = cheapest(both, 0.0, [true, true], [3.0, 1.0], rule);
        assert!(both.at(x, y, 4) <= aim * (1.0 + 1e-12));
        let cost = 3.0 / x + 1.0 / y;
        for k in 1..1000 {
            let x2 = f64::from(k) / 1000.0;
            let left = aim - 4e-8 * x2.powi(4);
            if left > 0.0 {
                let y2 = (left / 6e-8).powf(0.25).min(1.0);
                assert!(3.0 / x2 + 1.0 / y2 >= cost * (1.0 - 1e-2), "{x2} {y2}");
            }
        }
        // A segment that may not shrink keeps its scale; the other takes what is left.
        let (x, y) = cheapest(both, 0.0, [false, true], [3.0, 1.0], rule);
        assert_eq!(x, 1.0);
        assert_eq!(
            y, 0.1,
            "the carried part alone is above the aim: the largest shrink"
        );
    }

    /// An error after T that is not the model's sum of a carried and an own part to the order
    /// (here a carried part that falls only as the square of the scale before T; a largest
    /// value over points, whose point can move, does not follow the model either): where a try
    /// falls far short of what the parts predicted, they are no longer trusted and both scales
    /// shrink alike by the rule, which meets the tolerance.
    #[test]
    fn an_error_after_t_outside_the_model_shrinks_both_scales_alike() {
        let f = |[a, b]: [f64; 2]| 3e-8 * a.powi(2) + 1e-8 * b.powi(4);
        let (tried, chosen) = search_on(&split(), |s| [1e-9 * s[0].powi(4), f(s)]);
        assert_eq!(tried.len(), 4, "{tried:?}");
        assert_eq!(chosen.scenario.solver.step_stop, None, "{tried:?}");
        let last = *tried.last().unwrap();
        assert!(f(last) <= 1e-8, "{tried:?}");
        // The last shrink was alike in both scales.
        let [before, now] = [tried[tried.len() - 2], last];
        let (u, v) = (before[0] / now[0], before[1] / now[1]);
        assert!((u - v).abs() < 1e-12 && u > 1.0, "{tried:?}");
    }
}
