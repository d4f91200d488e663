//! The plan of a run's clock, made once from the scenario: the stiffness bound, the step budget
//! check, and the segments with their restarts and inserted points; and the gains and the
//! recording rule every grid point is finished with.

use super::entry::ClockError;
use super::grid::{Law, Point, Ramp, Segment};
use super::windows::{Frame, repeat_segments, window};
use crate::scenario::{ProtocolKind, Scenario, pre_t_gap};

/// The bound Λ(t) = A·c(t) + B of the closed loop's fastest mode.
#[derive(Debug, Clone, Copy)]
pub(super) struct Stiffness {
    pub a: f64,
    pub b: f64,
}

impl Stiffness {
    /// A from the disturbance-observer and consensus gains and spectra, B from ρ and ‖Q‖.
    pub fn of(scenario: &Scenario) -> Self {
        let spectra = &scenario.spectra;
        let p = &scenario.protocol;
        let disturbed = scenario.any_disturbance();
        let a_do = if disturbed {
            spectra.g0 * spectra.ktk_max
        } else {
            0.0
        };
        let a_cons = p.alpha * spectra.laplacian_max + spectra.ctc_max;
        let a = a_do.max(a_cons);
        let b = spectra.rho.value + if disturbed { spectra.q_norm } else { 0.0 };
        Self { a, b }
    }
}

impl Ramp {
    /// The steps in stiffness time the solver settings ask for in a segment of step scale
    /// `scale`.
    pub fn of(scenario: &Scenario, scale: f64) -> Self {
        let s = &scenario.solver;
        let limit = s.scheme.real_stability_limit();
        Self {
            z0: s.start_fraction * limit * scale,
            z_stab: s.stability_fraction * limit * scale,
            power: f64::from(s.scheme.order() + 1),
        }
    }
}

/// The steps of the segments before T and after it (`solver.step_scale` and
/// `solver.post_T_step_scale`); a protocol without a segment after T uses the first alone.
#[derive(Debug, Clone, Copy)]
pub(super) struct Ramps {
    pub pre_t: Ramp,
    pub post_t: Ramp,
}

impl Ramps {
    pub fn of(scenario: &Scenario) -> Self {
        let s = &scenario.solver;
        Self {
            pre_t: Ramp::of(scenario, s.step_scale),
            post_t: Ramp::of(scenario, s.post_t_step_scale),
        }
    }
}

/// Refuses a schedule that would need more than `solver.max_steps` steps, from an estimate made
/// before any point is computed.
pub(super) fn check_budget(
    scenario: &Scenario,
    st: Stiffness,
    ramps: Ramps,
) -> Result<(), ClockError> {
    let z_stab = ramps.pre_t.z_stab;
    let p = &scenario.protocol;
    let s = &scenario.solver;
    let (a, b) = (st.a, st.b);
    let (t0, t_end, t_star) = (p.t0, s.t_end, p.t_star());
    let eps = pre_t_gap(p, s);
    let lambda_max;
    let estimate = match p.kind {
        ProtocolKind::Prescribed if p.repeats() => {
            let (estimate, lambda) = super::windows::repeat_estimate(scenario, st, z_stab);
            lambda_max = lambda;
            estimate
        }
        ProtocolKind::Prescribed => {
            let pre_end = t_end.min(t_star);
            let tau_end = if t_end >= t_star - eps {
                s.tau_max
            } else {
                (p.t_prescribed / (t_star - pre_end)).ln()
            };
            let s_pre = a * (p.k1 * (pre_end - t0) + p.k2 * p.h * tau_end) + b * (pre_end - t0);
            let s_post = (a * p.k1 + b) * (t_end - t_star).max(0.0);
            lambda_max = a * (p.k1 + p.k2 * p.h / eps) + b;
            let pre = match s.dtau {
                Some(d) => tau_end / (d * s.step_scale),
                None => s_pre / z_stab,
            };
            let post = match s.dt {
                Some(d) => (t_end - t_star).max(0.0) / (d * s.post_t_step_scale),
                None => s_post / ramps.post_t.z_stab,
            };
            pre + post
        }
        ProtocolKind::Asymptotic => {
            lambda_max = a + b;
            match s.dt {
                Some(d) => (t_end - t0) / (d * s.step_scale),
                None => (a + b) * (t_end - t0) / z_stab,
            }
        }
    };
    let estimate = estimate
        + s.checkpoints.len() as f64
        + scenario.agents.len() as f64
        + scenario.links.instant_count_bound();
    if !(estimate.is_finite() && estimate <= s.max_steps as f64) {
        return Err(ClockError::TooManySteps {
            estimate: if estimate.is_finite() {
                estimate.ceil() as u64
            } else {
                u64::MAX
            },
            max: s.max_steps,
            lambda: lambda_max,
        });
    }
    Ok(())
}

/// c and g = g0·c from a point's remaining time.
#[derive(Debug, Clone, Copy)]
pub(super) struct Gains {
    kind: ProtocolKind,
    k1: f64,
    k2: f64,
    h: f64,
    pub g0: f64,
}

impl Gains {
    /// c at a point with remaining time `r` (`None` after T).
    pub fn c(&self, r: Option<f64>) -> f64 {
        match (self.kind, r) {
            (ProtocolKind::Asymptotic, _) => 1.0,
            (ProtocolKind::Prescribed, Some(r)) => self.k1 + self.k2 * self.h / r,
            (ProtocolKind::Prescribed, None) => self.k1,
        }
    }
}

/// Which points go into trajectory.csv besides the first, the last, T− and T: the first point at
/// or after each multiple of the interval from t0, and every checkpoint and onset.
#[derive(Debug, Clone)]
pub(super) struct RecordRule {
    pub t0: f64,
    pub interval: f64,
    /// Checkpoints and onsets after t0.
    pub marks: Vec<f64>,
}

/// Everything a cursor needs to walk the grid.
#[derive(Debug, Clone)]
pub(super) struct Plan {
    /// Before T and after it (prescribed), or the whole run (asymptotic).
    pub segments: Vec<Segment>,
    pub gains: Gains,
    pub record: RecordRule,
    /// For the asymptotic protocol, which has no segment before T: T− and T are the first point
    /// at or after t0 + T.
    pub asymptotic_t_star: Option<f64>,
}

impl Plan {
    /// The plan of the scenario's run.
    pub fn new(scenario: &Scenario, st: Stiffness, ramps: Ramps) -> Self {
        let p = &scenario.protocol;
        let t0 = p.t0;
        let mut onsets: Vec<f64> = scenario
            .agents
            .iter()
            .filter_map(|ag| ag.onset)
            .filter(|&t| t > t0)
            .collect();
        onsets.sort_by(f64::total_cmp);
        onsets.dedup();
        // Every instant the link model needs, moved out of (T⁻, t0 + T) already (§10.3).
        let links = scenario.links.instants();
        let (segments, asymptotic_t_star) = match p.kind {
            ProtocolKind::Prescribed if p.repeats() => (
                repeat_segments(Frame {
                    scenario,
                    st,
                    ramp: ramps.pre_t,
                    onsets: &onsets,
                    links: &links,
                }),
                None,
            ),
            ProtocolKind::Prescribed => (
                prescribed_segments(scenario, st, ramps, &onsets, &links),
                None,
            ),
            ProtocolKind::Asymptotic => (
                vec![asymptotic_segment(
                    scenario,
                    st,
                    ramps.pre_t,
                    &onsets,
                    &links,
                )],
                Some(p.t_star()),
            ),
        };
        let mut marks = scenario.solver.checkpoints.clone();
        marks.extend_from_slice(&onsets);
        Self {
            segments,
            gains: Gains {
                kind: p.kind,
                k1: p.k1,
                k2: p.k2,
                h: p.h,
                g0: scenario.spectra.g0,
            },
            record: RecordRule {
                t0,
                interval: scenario.solver.record_interval,
                marks,
            },
            asymptotic_t_star,
        }
    }
}

fn post_t(t: f64) -> Point {
    Point { t, r: None }
}

/// Checkpoints and onsets that `keep` selects, as points made by `point`.
pub(super) fn inserts(
    checkpoints: &[f64],
    onsets: &[f64],
    keep: impl Fn(f64) -> bool,
    point: impl Fn(f64) -> Point,
) -> Vec<Point> {
    checkpoints
        .iter()
        .chain(onsets)
        .copied()
        .filter(|&t| keep(t))
        .map(point)
        .collect()
}

/// The link instants strictly inside (from, to), as points made by `point`: the segment's bounds
/// are points of the grid already.
pub(super) fn link_points(
    links: &[f64],
    from: f64,
    to: f64,
    point: impl Fn(f64) -> Point,
) -> Vec<Point> {
    links
        .iter()
        .copied()
        .filter(|&t| t > from && t < to)
        .map(point)
        .collect()
}

/// The segment before T, and the one after it when the run reaches T, each on its own steps.
fn prescribed_segments(
    scenario: &Scenario,
    st: Stiffness,
    ramps: Ramps,
    onsets: &[f64],
    links: &[f64],
) -> Vec<Segment> {
    let p = &scenario.protocol;
    let s = &scenario.solver;
    let (t_end, t_star) = (s.t_end, p.t_star());
    let frame = Frame {
        scenario,
        st,
        ramp: ramps.pre_t,
        onsets,
        links,
    };
    let mut segments = vec![window(frame, 0).0];
    if t_end >= t_star {
        let law = Law::Linear {
            rate: st.a * p.k1 + st.b,
            fixed_dt: s.dt.map(|d| d * s.post_t_step_scale),
        };
        let ramp = ramps.post_t;
        segments.push(if t_end > t_star {
            // After the jump the closed loop restarts with a finite gain; an onset exactly at T
            // restarts the observer transient there.
            let mut starts = vec![(post_t(t_star), onsets.contains(&t_star))];
            starts.extend(
                onsets
                    .iter()
                    .filter(|&&t| t > t_star)
                    .map(|&t| (post_t(t), true)),
            );
            Segment {
                law,
                ramp,
                starts,
                end: post_t(t_end),
                inserts: inserts(&s.checkpoints, onsets, |t| t > t_star, post_t),
                links: link_points(links, t_star, t_end, post_t),
            }
        } else {
            // The run ends at T: the point at T alone.
            Segment {
                law,
                ramp,
                starts: Vec::new(),
                end: post_t(t_star),
                inserts: Vec::new(),
                links: Vec::new(),
            }
        });
    }
    segments
}

/// The asymptotic protocol's one segment; t0 + T is inserted, as the point the results report
/// as T− and T.
fn asymptotic_segment(
    scenario: &Scenario,
    st: Stiffness,
    ramp: Ramp,
    onsets: &[f64],
    links: &[f64],
) -> Segment {
    let p = &scenario.protocol;
    let s = &scenario.solver;
    let (t0, t_end, t_star) = (p.t0, s.t_end, p.t_star());
    let mut inserts = inserts(&s.checkpoints, onsets, |t| t < t_end, post_t);
    if t_star > t0 && t_star < t_end {
        inserts.push(post_t(t_star));
    }
    let mut starts = vec![(post_t(t0), true)];
    starts.extend(onsets.iter().map(|&t| (post_t(t), true)));
    Segment {
        law: Law::Linear {
            rate: st.a + st.b,
            fixed_dt: s.dt.map(|d| d * s.step_scale),
        },
        ramp,
        starts,
        end: post_t(t_end),
        inserts,
        links: link_points(links, t0, t_end, post_t),
    }
}
