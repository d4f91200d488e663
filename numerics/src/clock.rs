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

use crate::scenario::{ProtocolKind, Scenario, pre_t_gap};
use crate::spectra::Spectra;
use thiserror::Error;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum StepKind {
    /// Integrate from this point to the next.
    Step = 0,
    /// T− to T: the state carries over unchanged, μ falls back to 1.
    Jump = 1,
    /// The last point: evaluate outputs only.
    Final = 2,
}

impl StepKind {
    pub fn from_u32(v: u32) -> Option<Self> {
        match v {
            0 => Some(Self::Step),
            1 => Some(Self::Jump),
            2 => Some(Self::Final),
            _ => None,
        }
    }
}

/// One grid point and the step that leaves it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClockEntry {
    pub index: u64,
    pub kind: StepKind,
    /// Time of the grid point.
    pub t: f64,
    /// Step to the next point (0 for Jump and Final).
    pub h: f64,
    /// c at the stage times t, t + h/2, t + h.
    pub c: [f64; 3],
    /// g = g0·c at the same times.
    pub g: [f64; 3],
}

#[derive(Debug, Error, Clone, PartialEq)]
pub enum ClockError {
    #[error(
        "the step schedule needs about {estimate} steps, more than solver.max_steps = {max}; \
         the gains or spectra make the closed loop too stiff (Λ up to {lambda:e} 1/s) for a \
         run of this length — lower the gains, shorten solver.t_end, or raise solver.max_steps"
    )]
    TooManySteps {
        estimate: u64,
        max: u64,
        lambda: f64,
    },
    #[error("the step schedule degenerated at t = {t}: {why}")]
    Degenerate { t: f64, why: String },
}

/// The whole schedule, precomputed.
#[derive(Debug, Clone)]
pub struct Clock {
    entries: Vec<ClockEntry>,
    record: Vec<bool>,
    t_minus: usize,
    t_star: usize,
    /// Fastest-mode bound Λ = A·c + B.
    pub stiffness_a: f64,
    pub stiffness_b: f64,
}

#[derive(Debug, Clone, Copy)]
struct Point {
    t: f64,
    /// Remaining time t0 + T − t, kept separately before T: near T it is many orders of magnitude
    /// below t and cannot be recovered from t by subtraction.
    r: Option<f64>,
}

enum Segment {
    /// Prescribed protocol before T: S is a function of τ = ln(T/r).
    PreT { a: f64, b: f64 },
    /// Constant c: S linear in t.
    Linear { rate: f64 },
}

impl Clock {
    pub fn new(scenario: &Scenario) -> Result<Self, ClockError> {
        let spectra: &Spectra = &scenario.spectra;
        let p = &scenario.protocol;
        let s = &scenario.solver;
        let disturbed = scenario.any_disturbance();
        let a_do = if disturbed {
            spectra.g0 * spectra.ktk_max
        } else {
            0.0
        };
        let a_cons = p.alpha * spectra.laplacian_max + spectra.ctc_max;
        let a = a_do.max(a_cons);
        let b = spectra.rho.value + if disturbed { spectra.q_norm } else { 0.0 };
        let limit = s.scheme.real_stability_limit();
        let z_stab = s.stability_fraction * limit * s.step_scale;
        let z0 = s.start_fraction * limit * s.step_scale;
        let ramp_power = f64::from(s.scheme.order() + 1);

        let t0 = p.t0;
        let t_end = s.t_end;
        let t_star = p.t_star();
        let eps = pre_t_gap(p, s);

        // Estimate the step count before allocating anything.
        let lambda_max;
        let estimate = match p.kind {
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
                    Some(d) => (t_end - t_star).max(0.0) / (d * s.step_scale),
                    None => s_post / z_stab,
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
        let estimate = estimate + s.checkpoints.len() as f64 + scenario.agents.len() as f64;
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

        let mut onsets: Vec<f64> = scenario
            .agents
            .iter()
            .filter_map(|ag| ag.onset)
            .filter(|&t| t > t0)
            .collect();
        onsets.sort_by(f64::total_cmp);
        onsets.dedup();

        let ramp = Ramp {
            z0,
            z_stab,
            power: ramp_power,
        };
        let pre_t = |t: f64| Point {
            t,
            r: Some(t_star - t),
        };
        let post_t = |t: f64| Point { t, r: None };

        let mut points: Vec<Point> = Vec::new();
        let (t_minus, t_star_index);
        match p.kind {
            ProtocolKind::Prescribed => {
                let seg = Segment::PreT {
                    a: a * p.k1 + b,
                    b: a * p.k2 * p.h,
                };
                let pre_end = if t_end >= t_star - eps {
                    Point {
                        t: t0 + p.t_prescribed * (1.0 - (-s.tau_max).exp()),
                        r: Some(eps),
                    }
                } else {
                    pre_t(t_end)
                };
                let inserts: Vec<Point> = s
                    .checkpoints
                    .iter()
                    .chain(&onsets)
                    .copied()
                    .filter(|&t| t < pre_end.t)
                    .map(pre_t)
                    .collect();
                let events: Vec<Point> = onsets
                    .iter()
                    .copied()
                    .filter(|&t| t < pre_end.t)
                    .map(pre_t)
                    .collect();
                fill_segment(
                    &mut points,
                    &seg,
                    pre_t(t0),
                    pre_end,
                    &events,
                    &inserts,
                    &ramp,
                    s.dtau.map(|d| d * s.step_scale),
                    p.t_prescribed,
                )?;
                t_minus = points.len() - 1;
                if t_end >= t_star {
                    let seg = Segment::Linear { rate: a * p.k1 + b };
                    let post_inserts: Vec<Point> = s
                        .checkpoints
                        .iter()
                        .chain(&onsets)
                        .copied()
                        .filter(|&t| t > t_star)
                        .map(post_t)
                        .collect();
                    let post_events: Vec<Point> = onsets
                        .iter()
                        .copied()
                        .filter(|&t| t > t_star)
                        .map(post_t)
                        .collect();
                    // After the jump the closed loop restarts with a finite gain; an onset exactly
                    // at T restarts the observer transient there.
                    let restart = onsets.contains(&t_star);
                    if t_end > t_star {
                        fill_linear_from(
                            &mut points,
                            &seg,
                            post_t(t_star),
                            post_t(t_end),
                            &post_events,
                            &post_inserts,
                            &ramp,
                            s.dt.map(|d| d * s.step_scale),
                            restart,
                        )?;
                    } else {
                        points.push(post_t(t_star));
                    }
                    t_star_index = t_minus + 1;
                } else {
                    t_star_index = t_minus;
                }
            }
            ProtocolKind::Asymptotic => {
                let seg = Segment::Linear { rate: a + b };
                let mut inserts: Vec<Point> = s
                    .checkpoints
                    .iter()
                    .chain(&onsets)
                    .copied()
                    .filter(|&t| t < t_end)
                    .map(post_t)
                    .collect();
                if t_star > t0 && t_star < t_end {
                    inserts.push(post_t(t_star));
                }
                let events: Vec<Point> = onsets.iter().copied().map(post_t).collect();
                fill_linear_from(
                    &mut points,
                    &seg,
                    post_t(t0),
                    post_t(t_end),
                    &events,
                    &inserts,
                    &ramp,
                    s.dt.map(|d| d * s.step_scale),
                    true,
                )?;
                let idx = points
                    .iter()
                    .position(|pt| pt.t >= t_star)
                    .unwrap_or(points.len() - 1);
                t_minus = idx;
                t_star_index = idx;
            }
        }

        // Entries and gains.
        let c_of = |pt_r: Option<f64>| -> f64 {
            match (p.kind, pt_r) {
                (ProtocolKind::Asymptotic, _) => 1.0,
                (ProtocolKind::Prescribed, Some(r)) => p.k1 + p.k2 * p.h / r,
                (ProtocolKind::Prescribed, None) => p.k1,
            }
        };
        let g0 = spectra.g0;
        let last = points.len() - 1;
        let mut entries = Vec::with_capacity(points.len());
        for (k, pt) in points.iter().enumerate() {
            let (kind, h, c) = if k == last {
                (StepKind::Final, 0.0, [c_of(pt.r); 3])
            } else if k == t_minus && t_star_index == t_minus + 1 {
                (StepKind::Jump, 0.0, [c_of(pt.r); 3])
            } else {
                let next = points[k + 1];
                match (pt.r, next.r) {
                    (Some(r0), Some(r1)) => {
                        let h = r0 - r1;
                        let mid = r0 - 0.5 * h;
                        (
                            StepKind::Step,
                            h,
                            [c_of(Some(r0)), c_of(Some(mid)), c_of(Some(r1))],
                        )
                    }
                    _ => {
                        let h = next.t - pt.t;
                        (StepKind::Step, h, [c_of(pt.r); 3])
                    }
                }
            };
            if kind == StepKind::Step && !(h > 0.0 && h.is_finite()) {
                return Err(ClockError::Degenerate {
                    t: pt.t,
                    why: format!("step {k} has length {h:e}"),
                });
            }
            entries.push(ClockEntry {
                index: k as u64,
                kind,
                t: pt.t,
                h,
                c,
                g: c.map(|c| g0 * c),
            });
        }

        // Recording: t0, the first point at or after each multiple of the interval, T−, T,
        // checkpoints, onsets and t_end.
        let mut record = vec![false; entries.len()];
        let interval = s.record_interval;
        let mut next_multiple = 0u64;
        for (k, e) in entries.iter().enumerate() {
            let due = t0 + next_multiple as f64 * interval;
            if e.t >= due - 1e-9 * interval {
                record[k] = true;
                next_multiple = ((e.t - t0) / interval + 1e-9).floor() as u64 + 1;
            }
        }
        record[0] = true;
        record[last] = true;
        record[t_minus] = true;
        record[t_star_index] = true;
        for (k, e) in entries.iter().enumerate() {
            if s.checkpoints.contains(&e.t) || onsets.contains(&e.t) {
                record[k] = true;
            }
        }

        Ok(Self {
            entries,
            record,
            t_minus,
            t_star: t_star_index,
            stiffness_a: a,
            stiffness_b: b,
        })
    }

    pub fn entries(&self) -> &[ClockEntry] {
        &self.entries
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// Number of integration steps (grid intervals that are integrated).
    pub fn steps(&self) -> usize {
        self.entries
            .iter()
            .filter(|e| e.kind == StepKind::Step)
            .count()
    }

    /// Should grid point k go into trajectory.csv?
    pub fn is_recorded(&self, k: usize) -> bool {
        self.record[k]
    }

    /// Index of T− (the last point before the jump; for the asymptotic protocol the point at T).
    pub fn t_minus_index(&self) -> usize {
        self.t_minus
    }

    /// Index of the point at t0 + T (equal to `t_minus_index` when there is no jump).
    pub fn t_star_index(&self) -> usize {
        self.t_star
    }
}

struct Ramp {
    z0: f64,
    z_stab: f64,
    power: f64,
}

impl Ramp {
    /// Stiffness time after k steps from a restart, for real k: dS/dk = min(z_stab, z0·e^{S/p}),
    /// so the per-step error z^p·e^{−S} of the decaying stiff mode stays level while it decays.
    fn s_after(&self, k: f64, ramped: bool) -> f64 {
        if !ramped || self.z0 >= self.z_stab {
            return k * self.z_stab;
        }
        let p = self.power;
        let k_r = p * (1.0 - self.z0 / self.z_stab) / self.z0;
        if k <= k_r {
            -p * (-self.z0 * k / p).ln_1p()
        } else {
            p * (self.z_stab / self.z0).ln() + (k - k_r) * self.z_stab
        }
    }
}

/// Appends the points of the pre-T segment [start, end] (start included) to `out`.
#[allow(clippy::too_many_arguments)]
fn fill_segment(
    out: &mut Vec<Point>,
    seg: &Segment,
    start: Point,
    end: Point,
    events: &[Point],
    inserts: &[Point],
    ramp: &Ramp,
    fixed_dtau: Option<f64>,
    t_prescribed: f64,
) -> Result<(), ClockError> {
    let Segment::PreT { a, b } = *seg else {
        return Err(ClockError::Degenerate {
            t: start.t,
            why: "pre-T segment without pre-T rates".into(),
        });
    };
    let tau_of = |r: f64| (t_prescribed / r).ln();
    // S relative to the segment origin τ = 0 (t = t0): S(τ) = a·T·(1 − e^{−τ}) + b·τ.
    let s_of_tau = |tau: f64| a * t_prescribed * -(-tau).exp_m1() + b * tau;
    let mut natural: Vec<Point> = Vec::new();
    let mut starts = vec![start];
    starts.extend_from_slice(events);
    let end_tau = tau_of(end.r.unwrap_or(f64::MIN_POSITIVE));
    for (w, sub_start) in starts.iter().enumerate() {
        let sub_end_tau = starts
            .get(w + 1)
            .map_or(end_tau, |p| tau_of(p.r.unwrap_or(1.0)));
        let tau_a = tau_of(sub_start.r.unwrap_or(1.0));
        natural.push(*sub_start);
        let s_a = s_of_tau(tau_a);
        let s_b = s_of_tau(sub_end_tau);
        let mut tau_prev = tau_a;
        let mut k = 1u64;
        loop {
            let tau = match fixed_dtau {
                Some(d) => tau_a + k as f64 * d,
                None => {
                    let target = s_a + ramp.s_after(k as f64, true);
                    if target >= s_b {
                        break;
                    }
                    solve_tau(
                        target,
                        tau_prev,
                        sub_end_tau,
                        &s_of_tau,
                        a * t_prescribed,
                        b,
                    )
                }
            };
            if tau >= sub_end_tau - 1e-12 {
                break;
            }
            let r = t_prescribed * (-tau).exp();
            natural.push(Point {
                t: start.t + (start.r.unwrap_or(0.0) - r),
                r: Some(r),
            });
            tau_prev = tau;
            k += 1;
        }
    }
    natural.push(end);
    merge(out, natural, inserts, |p| p.r.map_or(p.t, |r| -r));
    Ok(())
}

/// S(τ) = target by Newton from the left; S is increasing and concave, so the iterates rise
/// monotonically to the root.
fn solve_tau(
    target: f64,
    mut tau: f64,
    tau_hi: f64,
    s_of_tau: &impl Fn(f64) -> f64,
    a_t: f64,
    b: f64,
) -> f64 {
    for _ in 0..100 {
        let f = s_of_tau(tau) - target;
        let df = a_t * (-tau).exp() + b;
        let step = f / df;
        let next = (tau - step).min(tau_hi);
        if (next - tau).abs() <= 1e-15 * tau.abs().max(1.0) {
            return next;
        }
        tau = next;
    }
    tau
}

/// Appends the points of a constant-gain segment [start, end] to `out`.
#[allow(clippy::too_many_arguments)]
fn fill_linear_from(
    out: &mut Vec<Point>,
    seg: &Segment,
    start: Point,
    end: Point,
    events: &[Point],
    inserts: &[Point],
    ramp: &Ramp,
    fixed_dt: Option<f64>,
    ramp_at_start: bool,
) -> Result<(), ClockError> {
    let Segment::Linear { rate } = *seg else {
        return Err(ClockError::Degenerate {
            t: start.t,
            why: "constant-gain segment without a rate".into(),
        });
    };
    let mut natural = Vec::new();
    let mut starts = vec![(start, ramp_at_start)];
    starts.extend(events.iter().map(|e| (*e, true)));
    for (w, (sub_start, ramped)) in starts.iter().enumerate() {
        let sub_end = starts.get(w + 1).map_or(end.t, |p| p.0.t);
        natural.push(*sub_start);
        let mut k = 1u64;
        loop {
            let t = match fixed_dt {
                Some(d) => sub_start.t + k as f64 * d,
                None => sub_start.t + ramp.s_after(k as f64, *ramped) / rate,
            };
            if t >= sub_end - 1e-12 * (sub_end - sub_start.t) {
                break;
            }
            natural.push(Point { t, r: None });
            k += 1;
        }
    }
    natural.push(end);
    merge(out, natural, inserts, |p| p.t);
    Ok(())
}

/// Sorted union of the natural grid and the inserted points; a natural point that nearly
/// coincides with an inserted one (within 1e-9 of the local step) yields to it.
fn merge(
    out: &mut Vec<Point>,
    natural: Vec<Point>,
    inserts: &[Point],
    key: impl Fn(&Point) -> f64,
) {
    let mut all: Vec<(Point, bool)> = natural.into_iter().map(|p| (p, false)).collect();
    all.extend(inserts.iter().map(|p| (*p, true)));
    all.sort_by(|x, y| key(&x.0).total_cmp(&key(&y.0)).then(y.1.cmp(&x.1)));
    let mut merged: Vec<(Point, bool)> = Vec::with_capacity(all.len());
    for (p, inserted) in all {
        if let Some((last, last_inserted)) = merged.last_mut() {
            let gap = (p.t - last.t).abs();
            let scale = p.r.map_or(p.t.abs().max(1.0), |r| r) * 1e-9;
            if gap <= scale.max(1e-300) || p.t == last.t {
                if inserted && !*last_inserted {
                    *last = p;
                    *last_inserted = true;
                }
                continue;
            }
        }
        merged.push((p, inserted));
    }
    out.extend(merged.into_iter().map(|(p, _)| p));
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scenario::{PAPER_EXAMPLE, ScenarioFile, apply_disturbance_overrides};

    fn paper() -> ScenarioFile {
        toml::from_str(PAPER_EXAMPLE).unwrap()
    }

    /// The clocks under test: (name, scenario file).
    fn variants() -> Vec<(&'static str, ScenarioFile)> {
        let mut sigma0 = paper();
        apply_disturbance_overrides(&mut sigma0, true, &[]);
        let mut late = paper();
        let overrides: Vec<_> = ["3@1.0=1,2,3,0", "5@4.5", "7@3.0", "9@1.7"]
            .iter()
            .map(|s| s.parse().unwrap())
            .collect();
        apply_disturbance_overrides(&mut late, true, &overrides);
        late.solver.checkpoints = vec![0.5, 1.0, 1.7000000001, 2.5, 4.5, 6.25, 9.99];
        let mut asym = paper();
        asym.protocol.kind = ProtocolKind::Asymptotic;
        let mut asym_late = late.clone();
        asym_late.protocol.kind = ProtocolKind::Asymptotic;
        let early = |t_end: f64| {
            let mut f = late.clone();
            f.solver.t_end = t_end;
            f.solver.checkpoints.retain(|&t| t <= t_end);
            f.disturbance
                .agents
                .retain(|a| a.onset.is_none_or(|t| t < t_end));
            f
        };
        let (short, at_t) = (early(2.5), early(3.0));
        let mut fixed = late.clone();
        fixed.solver.dtau = Some(0.01);
        fixed.solver.dt = Some(0.003);
        let mut euler = paper();
        euler.solver.scheme = crate::scenario::Scheme::Euler;
        euler.solver.step_scale = 0.5;
        vec![
            ("paper", paper()),
            ("sigma0", sigma0),
            ("late", late),
            ("asymptotic", asym),
            ("asymptotic-late", asym_late),
            ("t_end-before-T", short),
            ("t_end-at-T", at_t),
            ("fixed-steps", fixed),
            ("euler", euler),
        ]
    }

    /// FNV-1a over every bit of every entry and its recording flag, and the two indices.
    fn digest(
        items: impl Iterator<Item = (ClockEntry, bool)>,
        t_minus: usize,
        t_star: usize,
    ) -> (usize, u64) {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        let mut eat = |v: u64| {
            for b in v.to_le_bytes() {
                h ^= u64::from(b);
                h = h.wrapping_mul(0x0000_0100_0000_01b3);
            }
        };
        let mut n = 0;
        for (e, rec) in items {
            eat(e.index);
            eat(e.kind as u64);
            eat(e.t.to_bits());
            eat(e.h.to_bits());
            for v in e.c.iter().chain(&e.g) {
                eat(v.to_bits());
            }
            eat(u64::from(rec));
            n += 1;
        }
        eat(t_minus as u64);
        eat(t_star as u64);
        (n, h)
    }

    /// Length and digest of every variant's entries, recorded from the clock as it was before
    /// it became a cursor (commit 9727d6f): the grid must not move by one bit.
    const PINNED: [(&str, usize, u64); 9] = [
        ("paper", 9680, 0x113b4f5faf732248),
        ("sigma0", 1621, 0x01fcb122ce22df65),
        ("late", 9966, 0x59a4ad1f433826dd),
        ("asymptotic", 1146, 0xda1edd15ddad8eeb),
        ("asymptotic-late", 1432, 0x04237ae35595fa52),
        ("t_end-before-T", 1531, 0x256deab1fdf9486d),
        ("t_end-at-T", 7367, 0x1ba5ffcfb2d22ff9),
        ("fixed-steps", 4841, 0xdf58e9baa05fce24),
        ("euler", 26823, 0xbdc1d4ace3349b7d),
    ];

    #[test]
    fn entries_match_the_pinned_digests() {
        let variants = variants();
        assert_eq!(variants.len(), PINNED.len());
        for ((name, f), (pinned_name, len, hash)) in variants.into_iter().zip(PINNED) {
            assert_eq!(name, pinned_name);
            let s = Scenario::from_file(f).unwrap();
            let c = Clock::new(&s).unwrap();
            let d = digest(
                c.entries()
                    .iter()
                    .enumerate()
                    .map(|(k, e)| (*e, c.is_recorded(k))),
                c.t_minus_index(),
                c.t_star_index(),
            );
            assert_eq!(d, (len, hash), "{name}");
        }
    }
}
