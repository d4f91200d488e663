//! The clock of `protocol.after_T = "repeat"` (docs/model.md §3, §8): one prescribed-time window
//! of length T after another from t0 up to t_end, each with the τ-keyed grid of the first.
//!
//! Window k (from 0) is [t0 + kT, t0 + (k+1)T): its points carry their remaining time to its
//! own end, it stops at its own T− (ε before the end) and jumps, the state unchanged, to the
//! next window's start, where μ is 1 again. A window that t_end cuts short ends at t_end.

use super::grid::{Law, Point, Ramp, Segment};
use super::plan::{Stiffness, inserts, link_points};
use crate::scenario::{Scenario, pre_t_gap};

/// The run's time frame and what every segment of it is made from.
#[derive(Clone, Copy)]
pub(super) struct Frame<'a> {
    pub scenario: &'a Scenario,
    pub st: Stiffness,
    pub ramp: Ramp,
    /// Onsets after t0, sorted.
    pub onsets: &'a [f64],
    /// Link instants, already out of every skipped interval.
    pub links: &'a [f64],
}

/// Window `k` (from 0) of the prescribed protocol, [t0 + kT, t0 + (k+1)T), as a segment: from
/// its start to its T− (or to t_end, if that comes first), and whether it reaches its T−. Its
/// points carry their remaining time to the window's own end. With `hold_k1` window 0 is the
/// segment before T.
pub(super) fn window(f: Frame<'_>, k: u64) -> (Segment, bool) {
    let p = &f.scenario.protocol;
    let s = &f.scenario.solver;
    let (start_t, end_t) = (p.window_end(k), p.window_end(k + 1));
    let eps = pre_t_gap(p, s);
    let pre_t = |t: f64| Point {
        t,
        r: Some(end_t - t),
    };
    let reaches_t_minus = s.t_end >= end_t - eps;
    let end = if reaches_t_minus {
        Point {
            t: start_t + p.t_prescribed * (1.0 - (-s.tau_max).exp()),
            r: Some(eps),
        }
    } else {
        pre_t(s.t_end)
    };
    // Only the run's start and an onset start the stiff observer transient; at a later
    // window's start the state goes on smoothly and only the gain falls back.
    let mut starts = vec![(pre_t(start_t), k == 0 || f.onsets.contains(&start_t))];
    starts.extend(
        f.onsets
            .iter()
            .filter(|&&t| t > start_t && t < end.t)
            .map(|&t| (pre_t(t), true)),
    );
    let inside = |t: f64| t > start_t && t < end.t;
    let segment = Segment {
        law: pre_t_law(f, pre_t(start_t)),
        ramp: f.ramp,
        starts,
        end,
        inserts: inserts(&s.checkpoints, f.onsets, inside, pre_t),
        links: link_points(f.links, start_t, end.t, pre_t),
    };
    (segment, reaches_t_minus)
}

/// The law of a window whose first point is `origin`.
fn pre_t_law(f: Frame<'_>, origin: Point) -> Law {
    let p = &f.scenario.protocol;
    let s = &f.scenario.solver;
    Law::PreT {
        a: f.st.a * p.k1 + f.st.b,
        b: f.st.a * p.k2 * p.h,
        t_prescribed: p.t_prescribed,
        origin,
        fixed_dtau: s.dtau.map(|d| d * s.step_scale),
    }
}

/// The windows from t0 up to t_end, one segment each; a run that ends exactly on a window end
/// gets the point after its jump alone as its last segment.
pub(super) fn repeat_segments(f: Frame<'_>) -> Vec<Segment> {
    let p = &f.scenario.protocol;
    let t_end = f.scenario.solver.t_end;
    let mut segments = Vec::new();
    for k in 0u64.. {
        let start_t = p.window_end(k);
        if k > 0 && start_t >= t_end {
            let start = Point {
                t: start_t,
                r: Some(p.window_end(k + 1) - start_t),
            };
            segments.push(Segment {
                law: pre_t_law(f, start),
                ramp: f.ramp,
                starts: Vec::new(),
                end: start,
                inserts: Vec::new(),
                links: Vec::new(),
            });
            break;
        }
        let (segment, reaches_t_minus) = window(f, k);
        segments.push(segment);
        // t_end before this window's end (or in its skipped last ε): no jump, no next window.
        if !(reaches_t_minus && t_end >= p.window_end(k + 1)) {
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
            None => {
                (a * (p.k1 * (pre_end - start) + p.k2 * p.h * tau_end) + b * (pre_end - start))
                    .max(0.0)
                    / z_stab
            }
        }
    };
    let full = (windows - 1.0) * per_window(p.t0);
    let last = per_window(p.window_end((windows - 1.0) as u64));
    let lambda_max = a * (p.k1 + p.k2 * p.h / eps) + b;
    (full + last + windows, lambda_max)
}

#[cfg(test)]
mod tests {
    use super::super::{Clock, ClockEntry, StepKind};
    use crate::scenario::{PAPER_EXAMPLE, Scenario, ScenarioFile, apply_disturbance_overrides};

    fn paper(after_t: Option<&str>, t_end: f64) -> ScenarioFile {
        let mut f: ScenarioFile = toml::from_str(PAPER_EXAMPLE).unwrap();
        f.protocol.after_t = after_t.map(str::to_string);
        f.solver.t_end = t_end;
        f
    }

    fn entries(f: ScenarioFile) -> (Scenario, Clock, Vec<ClockEntry>) {
        let s = Scenario::from_file(f).unwrap();
        let c = Clock::new(&s).unwrap();
        let e = c.cursor().map(|p| p.entry).collect();
        (s, c, e)
    }

    /// Steps and gains of one window's entries, from its first point to its jump.
    fn window(e: &[ClockEntry], from: usize, jump: usize) -> Vec<[u64; 4]> {
        e[from..=jump]
            .iter()
            .map(|e| {
                [
                    e.h.to_bits(),
                    e.c[0].to_bits(),
                    e.c[1].to_bits(),
                    e.g[2].to_bits(),
                ]
            })
            .collect()
    }

    #[test]
    fn every_window_is_approached_on_the_grid_of_the_first() {
        // Without the example's checkpoints (3.5 and 5 would be points of window 2 only).
        let bare = |after_t| {
            let mut f = paper(after_t, 10.0);
            f.solver.checkpoints.clear();
            f
        };
        let (s, c, e) = entries(bare(Some("repeat")));
        let p = s.protocol;
        let ends = c.window_ends().to_vec();
        assert_eq!(ends.len(), 3);
        assert_eq!(ends[0], c.t_minus_index());
        assert_eq!(ends[0] + 1, c.t_star_index());
        let jumps: Vec<usize> = (0..e.len())
            .filter(|&i| e[i].kind == StepKind::Jump)
            .collect();
        assert_eq!(jumps, ends);
        let eps = crate::scenario::pre_t_gap(&p, &s.solver);
        for (k, &j) in (1u64..).zip(&ends) {
            // T− lies ε before t0 + kT, and the next window starts exactly there with μ = 1.
            let t_k = p.window_end(k);
            assert!((t_k - e[j].t - eps).abs() < 1e-14, "window {k}: {}", e[j].t);
            let start = &e[j + 1];
            assert_eq!(start.t, t_k);
            assert_eq!(start.c[0], p.k1 + p.k2 * p.h / p.t_prescribed);
            assert!(e[j].c[0] > 1e10, "the gain blows up before the jump");
        }
        // The first window is hold_k1's pre-T grid, bit for bit.
        let (_, held, h) = entries(bare(None));
        assert_eq!(held.t_minus_index(), ends[0]);
        assert_eq!(window(&e, 0, ends[0]), window(&h, 0, ends[0]));
        // Windows 2 and 3 start alike (no start ramp: no transient starts there) and are the
        // same grid in τ, so the same steps and gains, bit for bit.
        let (w2, w3) = (
            window(&e, ends[0] + 1, ends[1]),
            window(&e, ends[1] + 1, ends[2]),
        );
        assert!(w2 == w3, "windows 2 and 3 differ");
        // Near its end a later window steps as the first does: the last full steps are uniform in
        // τ, so their lengths in t agree to the phase of the start ramp, within e^{Δτ} ≈ 1.004.
        for &j in &ends[1..] {
            let (first, later) = (e[ends[0] - 2].h, e[j - 2].h);
            assert!((later / first - 1.0).abs() < 0.01, "{first:e} vs {later:e}");
        }
        // The partial last window ends at t_end with the last point.
        let fin = e.last().unwrap();
        assert_eq!((fin.kind, fin.t), (StepKind::Final, 10.0));
    }

    #[test]
    fn a_run_ending_on_a_window_end_ends_on_the_point_after_the_jump() {
        let (_, c, e) = entries(paper(Some("repeat"), 9.0));
        assert_eq!(c.window_ends().len(), 3);
        let fin = e.last().unwrap();
        assert_eq!((fin.kind, fin.t), (StepKind::Final, 9.0));
        assert_eq!(e[e.len() - 2].kind, StepKind::Jump);
        // Ending before the second window's end: one window end.
        let (_, c, _) = entries(paper(Some("repeat"), 5.0));
        assert_eq!(c.window_ends().len(), 1);
    }

    #[test]
    fn onsets_and_checkpoints_of_later_windows_are_grid_points() {
        let mut f = paper(Some("repeat"), 10.0);
        let late = ["3@4.5", "5@6.0"].map(|s| s.parse().unwrap());
        apply_disturbance_overrides(&mut f, false, &late);
        f.solver.checkpoints = vec![5.0, 7.25, 9.5];
        let (_, c, e) = entries(f);
        for t in [4.5, 5.0, 6.0, 7.25, 9.5] {
            assert!(e.iter().any(|x| x.t == t), "{t} is not a grid point");
        }
        assert_eq!(c.window_ends().len(), 3);
        // The clock of the same scenario from a hand-over count finds the same window ends.
        let (s, _, _) = entries(paper(Some("repeat"), 10.0));
        let again = Clock::with_count(&s, Clock::new(&s).unwrap().count()).unwrap();
        assert_eq!(again.window_ends(), Clock::new(&s).unwrap().window_ends());
    }

    #[test]
    fn the_step_budget_counts_every_window() {
        let (s, c, _) = entries(paper(Some("repeat"), 10.0));
        let mut f = s.resolved.clone();
        f.solver.max_steps = c.steps() as u64 / 2;
        let s = Scenario::from_file(f).unwrap();
        assert!(matches!(
            Clock::new(&s),
            Err(super::super::ClockError::TooManySteps { .. })
        ));
    }
}
