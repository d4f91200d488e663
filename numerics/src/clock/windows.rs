//! The clock of `protocol.after_T = "repeat"` (docs/model.md §3, §8): one prescribed-time window
//! of length T after another from t0 up to t_end, each with the τ-keyed grid of the first.
//!
//! Window k (from 0) is [t0 + kT, t0 + (k+1)T): its points carry their remaining time to its
//! own end, it stops at its own T− (ε before the end) and jumps, the state unchanged, to the
//! next window's start, where μ is 1 again. A window that t_end cuts short ends at t_end.

use super::grid::{Law, Point, Ramp, Segment};
use super::plan::{Stiffness, inserts, link_points};
use crate::scenario::{Scenario, pre_t_gap};

/// The windows from t0 up to t_end, one segment each; a run that ends exactly on a window end
/// gets that point alone as its last segment.
pub(super) fn repeat_segments(
    scenario: &Scenario,
    st: Stiffness,
    ramp: Ramp,
    onsets: &[f64],
    links: &[f64],
) -> Vec<Segment> {
    let p = &scenario.protocol;
    let s = &scenario.solver;
    let t_end = s.t_end;
    let eps = pre_t_gap(p, s);
    let mut segments = Vec::new();
    for k in 0u64.. {
        let (start_t, end_t) = (p.window_end(k), p.window_end(k + 1));
        let pre_t = |t: f64| Point {
            t,
            r: Some(end_t - t),
        };
        let start = pre_t(start_t);
        let law = Law::PreT {
            a: st.a * p.k1 + st.b,
            b: st.a * p.k2 * p.h,
            t_prescribed: p.t_prescribed,
            origin: start,
            fixed_dtau: s.dtau.map(|d| d * s.step_scale),
        };
        if k > 0 && start_t >= t_end {
            // The run ends where the last window ended: the point after its jump alone.
            segments.push(Segment {
                law,
                ramp,
                starts: Vec::new(),
                end: start,
                inserts: Vec::new(),
                links: Vec::new(),
            });
            break;
        }
        let reaches_t_minus = t_end >= end_t - eps;
        let end = if reaches_t_minus {
            Point {
                t: start_t + p.t_prescribed * (1.0 - (-s.tau_max).exp()),
                r: Some(eps),
            }
        } else {
            pre_t(t_end)
        };
        // Only the run's start and an onset start the stiff observer transient; at a later
        // window's start the state goes on smoothly and only the gain falls back.
        let mut starts = vec![(start, k == 0 || onsets.contains(&start_t))];
        starts.extend(
            onsets
                .iter()
                .filter(|&&t| t > start_t && t < end.t)
                .map(|&t| (pre_t(t), true)),
        );
        let inside = |t: f64| t > start_t && t < end.t;
        segments.push(Segment {
            law,
            ramp,
            starts,
            end,
            inserts: inserts(&s.checkpoints, onsets, inside, pre_t),
            links: link_points(links, start_t, end.t, pre_t),
        });
        // t_end before this window's end (or in its skipped last ε): no jump, no next window.
        if !(reaches_t_minus && t_end >= end_t) {
            break;
        }
    }
    segments
}

/// The step estimate of the windows (and the largest Λ), as `check_budget` makes it for the
/// one window of `hold_k1`.
pub(super) fn repeat_estimate(scenario: &Scenario, st: Stiffness, z_stab: f64) -> (f64, f64) {
    let p = &scenario.protocol;
    let s = &scenario.solver;
    let eps = pre_t_gap(p, s);
    let (a, b) = (st.a, st.b);
    let windows = ((s.t_end - p.t0) / p.t_prescribed).ceil().max(1.0);
    // A full window costs the same in τ wherever it lies.
    let per_window = |start: f64| {
        let end_t = start + p.t_prescribed;
        let pre_end = s.t_end.min(end_t);
        let tau_end = if s.t_end >= end_t - eps {
            s.tau_max
        } else {
            (p.t_prescribed / (end_t - pre_end)).ln()
        };
        match s.dtau {
            Some(d) => tau_end / (d * s.step_scale),
            None => (a * (p.k1 * (pre_end - start) + p.k2 * p.h * tau_end) + b * (pre_end - start))
                .max(0.0)
                / z_stab,
        }
    };
    let full = (windows - 1.0) * per_window(p.t0);
    let last = per_window(p.window_end((windows - 1.0) as u64));
    let lambda_max = a * (p.k1 + p.k2 * p.h / eps) + b;
    (full + last + windows, lambda_max)
}
