//! The error estimate every run reports in summary.json (docs/model.md §8, "Error estimate"):
//! Richardson extrapolation against a second, coarse pass of the same scenario in the same
//! process, on the grid of twice the step (the step scale of every segment × 2, so every
//! derived step, the start ramp and any fixed `dtau`/`dt` double). For a scheme of order p the
//! fine run's error is then about (coarse − fine)/(2^p − 1). The estimate is made at every checkpoint and at T− for
//! E_ŷ, E_y and the observer error, and is never reported below the round-off floor of the
//! quantity: the spacing of doubles of the values it is a difference of. A quantity whose
//! estimate is within `ROUND_OFF_BOUND` of that floor is flagged `round_off_bound`: smaller
//! steps cannot make it more accurate (E at t = T, where it has collapsed to ~1e-11, is one),
//! so it is left out of `overall_relative`, which the tolerance's step control reads, like an
//! ODE solver's absolute tolerance.
//!
//! This module owns the bookkeeping (which points, the fine values, the floors, the combination);
//! the coarse pass itself runs the in-process network (`crate::simulate::coarse_pass`) on a thread
//! of its own and hands its samples over through a [`CoarsePass`]. `ptbc simulate` and the
//! coordinator of `ptbc run` start it from the same scenario, so both report the same numbers.

use crate::agent::TelemetryLayout;
use crate::clock::Clock;
use serde::{Deserialize, Serialize};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;

/// The method, as summary.json names it.
pub const METHOD: &str = "Richardson extrapolation: a second in-process pass on the grid of \
twice the step (step_scale × 2); estimate = (coarse − fine)/(2^p − 1) for a scheme of order p, \
at least the round-off floor";

/// The quantities estimated, in the order of [`Sample::values`].
const QUANTITIES: usize = 3;

/// The round-off floor of a difference a − b of two computed vectors, in units of
/// ε(‖a‖ + ‖b‖): the values carry the rounding of every step before them, not just one. Measured
/// at T− of the paper example (where E ≈ 1e-11 is such a difference of values of order 10),
/// against tools/reference.py --tight: the observer error is off by 8 units, E_ŷ and E_y by
/// less than 1.
const ROUND_OFF_UNITS: f64 = 16.0;

/// An estimate at most this many round-off floors is round-off's, not the steps': the
/// Richardson difference of two runs that differ only by rounding is a few floors at most.
pub const ROUND_OFF_BOUND: f64 = 4.0;

/// Which grid points the estimate is made at: every checkpoint and t_end (by time, which both
/// grids contain exactly) and T− (by index, which differs between the grids).
#[derive(Debug, Clone)]
pub struct Probe {
    checkpoints: Vec<f64>,
    t_minus_index: usize,
    last_index: usize,
}

impl Probe {
    /// For a run over `clock` with these (sorted) checkpoints.
    pub fn new(checkpoints: &[f64], clock: &Clock) -> Self {
        Self {
            checkpoints: checkpoints.to_vec(),
            t_minus_index: clock.t_minus_index(),
            last_index: clock.len().saturating_sub(1),
        }
    }

    /// Whether grid point `k` at time `t` is one of the probe's points.
    pub fn wants(&self, k: usize, t: f64) -> bool {
        k == self.t_minus_index
            || k == self.last_index
            || self
                .checkpoints
                .binary_search_by(|c| c.total_cmp(&t))
                .is_ok()
    }

    /// The sample of grid point `k` at `t` with metrics `values` (E_ŷ, E_y, observer error).
    pub fn sample(&self, k: usize, t: f64, values: [f64; QUANTITIES]) -> Sample {
        Sample {
            t,
            t_minus: k == self.t_minus_index,
            values,
        }
    }
}

/// E_ŷ, E_y and the observer error at one probe point of one pass.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    /// Time of the point.
    pub t: f64,
    /// Whether it is T−.
    pub t_minus: bool,
    /// E_ŷ, E_y, observer error.
    pub values: [f64; QUANTITIES],
}

/// The run's side of the estimate: its samples at the probe points, with their floors. The
/// result writer and the tolerance's estimating pass (`crate::simulate::estimate`) both keep
/// one, so both make the same estimate.
#[derive(Debug, Clone)]
pub struct FineProbe {
    probe: Probe,
    fine: Vec<FineSample>,
}

impl FineProbe {
    /// For a run over `clock` with these (sorted) checkpoints.
    pub fn new(checkpoints: &[f64], clock: &Clock) -> Self {
        Self {
            probe: Probe::new(checkpoints, clock),
            fine: Vec::new(),
        }
    }

    /// Grid point `k` at `t` with metrics `values` (E_ŷ, E_y, observer error) and every agent's
    /// telemetry: kept when it is a probe point.
    pub fn push(
        &mut self,
        (k, t): (usize, f64),
        values: [f64; QUANTITIES],
        (layout, signs): (TelemetryLayout, &[i8]),
        telemetry: &[f64],
    ) {
        if self.probe.wants(k, t) {
            let sample = self.probe.sample(k, t, values);
            self.fine
                .push(FineSample::new(sample, layout, signs, telemetry));
        }
    }

    /// The estimate against the coarse pass's `coarse` for a scheme of `order`.
    pub fn estimate(&self, coarse: &CoarseResult, order: u32) -> ErrorEstimate {
        combine(&self.fine, coarse, order)
    }
}

/// A probe point of the run itself: its sample and the round-off floors of its values.
#[derive(Debug, Clone, Copy)]
pub(super) struct FineSample {
    sample: Sample,
    floor: [f64; QUANTITIES],
}

impl FineSample {
    /// The sample with the floors from every agent's telemetry: a difference of two computed
    /// vectors is known to no better than a few ε(‖a‖ + ‖b‖), whatever the solver.
    pub(super) fn new(
        sample: Sample,
        layout: TelemetryLayout,
        signs: &[i8],
        telemetry: &[f64],
    ) -> Self {
        let len = layout.len();
        let norm = |v: &[f64]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
        let rec = |i: usize| &telemetry[i * len..(i + 1) * len];
        let (yhat1, y1) = (norm(layout.yhat(rec(0))), norm(layout.y(rec(0))));
        let mut floor = [0.0; QUANTITIES];
        for i in 0..signs.len() {
            let (yhat, y) = (norm(layout.yhat(rec(i))), norm(layout.y(rec(i))));
            if i > 0 {
                floor[0] += yhat1 + yhat;
                floor[1] += y1 + y;
            }
            floor[2] = floor[2].max(y + yhat);
        }
        Self {
            sample,
            floor: floor.map(|f| f * ROUND_OFF_UNITS * f64::EPSILON),
        }
    }
}

/// The coarse pass, running on a thread of its own.
#[derive(Debug)]
pub struct CoarsePass {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<Result<CoarseResult, String>>>,
}

/// What the coarse pass found.
#[derive(Debug, Clone)]
pub struct CoarseResult {
    /// Its integration steps.
    pub steps: usize,
    /// Its samples at the probe points, in grid order.
    pub samples: Vec<Sample>,
}

impl CoarsePass {
    /// A pass running on `thread`, which stops early (with an error) once `stop` is set.
    pub fn new(stop: Arc<AtomicBool>, thread: JoinHandle<Result<CoarseResult, String>>) -> Self {
        Self {
            stop,
            thread: Some(thread),
        }
    }

    /// A pass that could not be made, for the reason `why`.
    pub fn unavailable(why: String) -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        let thread = std::thread::spawn(move || Err(why));
        Self::new(stop, thread)
    }

    /// Waits for the pass (asking it to stop first unless `complete`).
    pub fn join(mut self, complete: bool) -> Result<CoarseResult, String> {
        if !complete {
            self.stop.store(true, Ordering::Relaxed);
        }
        match self.thread.take().map(JoinHandle::join) {
            Some(Ok(r)) => r,
            Some(Err(_)) => Err("the coarse pass panicked".into()),
            None => Err("the coarse pass was not started".into()),
        }
    }
}

impl Drop for CoarsePass {
    /// A pass whose run ended without a summary is not waited for.
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
    }
}

/// One quantity at one point: its value in the run, the estimate of its error and the floor.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Estimated {
    /// The run's value.
    pub value: f64,
    /// The estimated absolute error (≥ `round_off`).
    pub error: f64,
    /// The round-off floor: no double-precision run can know the value better.
    pub round_off: f64,
    /// `error` ≤ `ROUND_OFF_BOUND` × `round_off`: smaller steps would not lower it, so it
    /// does not count in `overall_relative`.
    pub round_off_bound: bool,
}

/// The estimate at one checkpoint or at T−.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PointEstimate {
    /// Time of the point.
    pub t: f64,
    /// `T-`, or `checkpoint` (a checkpoint or t_end).
    pub at: String,
    /// E_ŷ.
    #[serde(rename = "E_yhat")]
    pub e_yhat: Estimated,
    /// E_y.
    #[serde(rename = "E_y")]
    pub e_y: Estimated,
    /// max_i ‖y_i − ŷ_i‖.
    pub observer_error: Estimated,
    /// The largest error / |value| of the three, round-off-bound ones included.
    pub relative: f64,
}

/// summary.json's `error_estimate`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ErrorEstimate {
    /// How the estimate was made.
    pub method: String,
    /// The scheme's order p.
    pub order: u32,
    /// Integration steps of the coarse pass.
    pub coarse_steps: usize,
    /// The largest error / |value| over the checkpoints and t_end of the quantities that are
    /// not round-off-bound (T− not included: there E ≈ 1e-11 is a difference of values of
    /// order 10, and its relative error is round-off's). What `solver.tolerance` bounds; 0 when
    /// every quantity is round-off-bound.
    pub overall_relative: Option<f64>,
    /// How many of the `estimated` values are round-off-bound (left out of
    /// `overall_relative`): when most are, a tolerance "met" is met at those values' floor.
    /// Absent (0) in the summaries of earlier versions.
    #[serde(default)]
    pub round_off_bound: usize,
    /// The values at the checkpoints and t_end (three a point) `overall_relative` is made of.
    #[serde(default)]
    pub estimated: usize,
    /// At every checkpoint, at T− and at t_end, in time order.
    pub points: Vec<PointEstimate>,
}

/// The estimate from the run's probe points `fine` and the coarse pass's result: every point
/// both passes reached.
pub(super) fn combine(fine: &[FineSample], coarse: &CoarseResult, order: u32) -> ErrorEstimate {
    let factor = 2f64.powi(order as i32) - 1.0;
    let mut points = Vec::with_capacity(fine.len());
    for f in fine {
        let Some(c) = coarse
            .samples
            .iter()
            .find(|c| c.t_minus == f.sample.t_minus && (c.t_minus || c.t == f.sample.t))
        else {
            continue;
        };
        let q = |i: usize| {
            let value = f.sample.values[i];
            let round_off = f.floor[i];
            let error = ((c.values[i] - value) / factor).abs().max(round_off);
            Estimated {
                value,
                error,
                round_off,
                round_off_bound: error <= ROUND_OFF_BOUND * round_off,
            }
        };
        let (e_yhat, e_y, observer_error) = (q(0), q(1), q(2));
        let relative = largest_relative(&[e_yhat, e_y, observer_error], |_| true);
        points.push(PointEstimate {
            t: f.sample.t,
            at: if f.sample.t_minus { "T-" } else { "checkpoint" }.into(),
            e_yhat,
            e_y,
            observer_error,
            relative,
        });
    }
    let mut estimate = ErrorEstimate {
        method: METHOD.into(),
        order,
        coarse_steps: coarse.steps,
        overall_relative: None,
        round_off_bound: 0,
        estimated: 0,
        points,
    };
    estimate.overall_relative = estimate.relative_where(|_| true);
    let counted = || estimate.checkpoint_values();
    let (estimated, bound) = (
        counted().count(),
        counted().filter(|e| e.round_off_bound).count(),
    );
    (estimate.estimated, estimate.round_off_bound) = (estimated, bound);
    estimate
}

impl ErrorEstimate {
    /// `overall_relative` of the checkpoints (and t_end) whose time `counts`: the largest
    /// error / |value| of their quantities that are not round-off-bound; `None` when no
    /// checkpoint counts. The step control reads it per segment of the clock.
    pub fn relative_where(&self, counts: impl Fn(f64) -> bool) -> Option<f64> {
        self.points
            .iter()
            .filter(|p| p.at == "checkpoint" && counts(p.t))
            .map(|p| {
                let q = [p.e_yhat, p.e_y, p.observer_error];
                largest_relative(&q, |e| !e.round_off_bound)
            })
            .reduce(f64::max)
    }

    /// Every quantity at the checkpoints and t_end: the values `overall_relative` is made of.
    fn checkpoint_values(&self) -> impl Iterator<Item = &Estimated> {
        self.points
            .iter()
            .filter(|p| p.at == "checkpoint")
            .flat_map(|p| [&p.e_yhat, &p.e_y, &p.observer_error])
    }
}

/// The largest error / |value| of the quantities `counted` (0 when none is).
fn largest_relative(q: &[Estimated], counted: impl Fn(&Estimated) -> bool) -> f64 {
    q.iter()
        .filter(|e| e.value != 0.0 && counted(e))
        .map(|e| e.error / e.value.abs())
        .fold(0.0, f64::max)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fine(t: f64, t_minus: bool, values: [f64; 3], floor: [f64; 3]) -> FineSample {
        FineSample {
            sample: Sample { t, t_minus, values },
            floor,
        }
    }

    /// A coarse pass of 10 steps with samples (t, whether T−, values).
    fn coarse(samples: &[(f64, bool, [f64; 3])]) -> CoarseResult {
        CoarseResult {
            steps: 10,
            samples: samples
                .iter()
                .map(|&(t, t_minus, values)| Sample { t, t_minus, values })
                .collect(),
        }
    }

    /// (coarse − fine)/(2^p − 1) at the points both passes have, floored at round-off; the
    /// overall figure leaves T− out.
    #[test]
    fn the_estimate_is_richardsons_floored_at_round_off() {
        let fine = [
            fine(1.0, false, [1.0, 2.0, 4.0], [1e-15; 3]),
            fine(2.9, true, [1e-11, 2e-11, 1e-11], [1e-14; 3]),
            fine(5.0, false, [1.0, 1.0, 1.0], [1e-15; 3]),
        ];
        let coarse = coarse(&[
            (1.0, false, [1.0 + 15e-6, 2.0 - 30e-6, 4.0]),
            // T− lies elsewhere on the coarse grid.
            (2.8, true, [1.1e-11, 2e-11, 1e-11]),
        ]);
        let e = combine(&fine, &coarse, 4);
        assert_eq!(e.points.len(), 2, "t = 5 is not on the coarse pass");
        let p = &e.points[0];
        assert!((p.e_yhat.error - 1e-6).abs() < 1e-15);
        assert!((p.e_y.error - 2e-6).abs() < 1e-15);
        assert_eq!(p.observer_error.error, 1e-15, "no difference: the floor");
        assert!((p.relative - 1e-6).abs() < 1e-15);
        let tm = &e.points[1];
        assert_eq!(tm.at, "T-");
        assert_eq!(tm.e_y.error, 1e-14);
        assert!((tm.relative - 1e-12 / 15.0 / 1e-11).abs() < 1e-9);
        assert_eq!(e.overall_relative, Some(p.relative));
        // Per segment: t = 1 alone, and none of its points after t = 5.
        assert_eq!(e.relative_where(|t| t < 2.0), Some(p.relative));
        assert_eq!(e.relative_where(|t| t > 5.0), None);
        // The observer error at t = 1 did not move: at its floor.
        assert_eq!((e.round_off_bound, e.estimated), (1, 3));
    }

    /// A checkpoint where E has collapsed to round-off (t = T of a run with T = 2): its
    /// estimate is the floor and its relative error 1e-2, but it is flagged and left out of
    /// the overall figure, which the step control reads; a quantity a little above four
    /// floors counts again.
    #[test]
    fn round_off_bound_quantities_do_not_count_overall() {
        let fine = [
            fine(1.0, false, [1.0, 2.0, 4.0], [1e-15; 3]),
            fine(2.0, false, [1e-11, 2e-11, 1e-10], [1e-13, 1e-13, 1e-14]),
        ];
        let coarse = coarse(&[
            (1.0, false, [1.0 + 15e-9, 2.0, 4.0]),
            // E_yhat 2 floors off, E_y at the floor, the observer error 4.5 floors.
            (2.0, false, [1e-11 + 30e-13, 2e-11, 1e-10 + 15.0 * 4.5e-14]),
        ]);
        let e = combine(&fine, &coarse, 4);
        let p = &e.points[1];
        assert!(p.e_yhat.round_off_bound && p.e_y.round_off_bound, "{p:?}");
        assert!(!p.observer_error.round_off_bound, "{p:?}");
        assert!((p.relative - 0.02).abs() < 1e-9, "{p:?}");
        let observer = p.observer_error.error / 1e-10;
        assert!(
            (e.overall_relative.unwrap() - observer).abs() < 1e-12,
            "{e:?}"
        );
        assert!(!e.points[0].e_yhat.round_off_bound);
        // E_y and the observer error at t = 1 did not move either.
        assert_eq!((e.round_off_bound, e.estimated), (4, 6), "{e:?}");
        // Without the observer error's excess, only t = 1 counts.
        let mut coarse = coarse;
        coarse.samples[1].values[2] = 1e-10;
        let e = combine(&fine, &coarse, 4);
        assert!((e.overall_relative.unwrap() - 1e-9).abs() < 1e-15, "{e:?}");
    }
}
