//! The mathematics of the paper's example, checked against closed forms, convergence orders and
//! docs/model.md §9. Everything here runs the same step function the agent processes run.

use ptbc_numerics::scenario::{PAPER_EXAMPLE, ProtocolKind, ScenarioFile, Scheme};
use ptbc_numerics::{Clock, ClockEntry, MetricsRow, Scenario, TelemetryLayout, results, simulate};

fn paper() -> ScenarioFile {
    toml::from_str(PAPER_EXAMPLE).unwrap()
}

struct Run {
    scenario: Scenario,
    clock: Clock,
    rows: Vec<MetricsRow>,
    /// Telemetry of every agent at every grid point whose time is in `keep`.
    kept: Vec<(f64, Vec<f64>)>,
}

fn run_with(file: ScenarioFile, keep: &[f64]) -> Run {
    let scenario = Scenario::from_file(file).unwrap();
    let clock = Clock::new(&scenario).unwrap();
    let layout = TelemetryLayout {
        n: scenario.n(),
        m: scenario.m(),
    };
    let mut rows = Vec::with_capacity(clock.len());
    let mut kept = Vec::new();
    simulate::run_grid(&scenario, &clock, |e, _, tel| {
        rows.push(results::metrics_row(
            e.t,
            layout,
            scenario.graph.signs(),
            tel,
        ));
        if keep.contains(&e.t) {
            kept.push((e.t, tel.to_vec()));
        }
        Ok(())
    })
    .unwrap();
    Run {
        scenario,
        clock,
        rows,
        kept,
    }
}

fn run(file: ScenarioFile) -> Run {
    run_with(file, &[])
}

impl Run {
    fn at(&self, t: f64) -> &MetricsRow {
        self.rows
            .iter()
            .find(|r| r.t == t)
            .unwrap_or_else(|| panic!("no grid point at t = {t}"))
    }
    fn t_minus(&self) -> &MetricsRow {
        &self.rows[self.clock.t_minus_index()]
    }
    fn after_t(&self) -> &[MetricsRow] {
        &self.rows[self.clock.t_star_index()..]
    }
}

fn scaled(scale: f64, scheme: Scheme) -> ScenarioFile {
    let mut f = paper();
    f.solver.step_scale = Some(scale);
    f.solver.scheme = scheme;
    f.solver.t_end = 2.9;
    f.solver.checkpoints = vec![1.0, 2.0, 2.9];
    f
}

#[test]
fn paper_example_reaches_consensus_at_t_minus() {
    let r = run(paper());
    let tm = r.t_minus();
    assert!(tm.e_yhat <= 1e-9, "E_yhat(T-) = {:e}", tm.e_yhat);
    assert!(tm.e_y <= 1e-8, "E_y(T-) = {:e}", tm.e_y);
    // T- is T·(1 − e^{−τ_max}) and every checkpoint is hit exactly.
    assert_eq!(tm.t, 3.0 * (1.0 - (-25.0f64).exp()));
    for t in [1.0, 2.0, 2.9, 2.99, 2.999, 3.0, 3.5, 5.0, 10.0] {
        r.at(t);
    }
    // Near T the error shrinks like (T − t) (docs/model.md §9): E(2.999)/E(2.99) ≈ 0.1.
    let ratio = r.at(2.999).e_yhat / r.at(2.99).e_yhat;
    assert!((0.07..0.15).contains(&ratio), "{ratio}");
}

#[test]
fn rk4_self_convergence_is_fourth_order() {
    let e: Vec<f64> = [1.0, 0.5, 0.25]
        .iter()
        .map(|&s| run(scaled(s, Scheme::Rk4)).at(2.9).e_yhat)
        .collect();
    let change = (e[0] - e[1]).abs() / e[1];
    assert!(
        change < 1e-8,
        "halving the step changed E_yhat(2.9) by {change:e} relative"
    );
    let ratio = (e[0] - e[1]) / (e[1] - e[2]);
    assert!(
        (12.0..20.0).contains(&ratio),
        "RK4 error ratio on halving: {ratio} (16 expected)"
    );
}

#[test]
fn euler_self_convergence_is_first_order() {
    let e: Vec<f64> = [1.0, 0.5, 0.25]
        .iter()
        .map(|&s| run(scaled(s, Scheme::Euler)).at(2.9).e_yhat)
        .collect();
    let ratio = (e[0] - e[1]) / (e[1] - e[2]);
    assert!(
        (1.6..2.4).contains(&ratio),
        "Euler error ratio on halving: {ratio} (2 expected)"
    );
}

/// In the example Q and KᵀK are diagonal, so the disturbance-observer error of component k is
/// e_k(t) = e_k(0)·exp(q_k·t − g0·K_kk²·∫c), ∫c = k1·t + k2·h·ln(T/(T − t)).
fn disturbance_mismatch(scale: f64) -> f64 {
    let times = [0.005, 0.01, 0.02];
    let mut f = paper();
    f.solver.step_scale = Some(scale);
    f.solver.t_end = 0.05;
    f.solver.checkpoints = times.to_vec();
    let r = run_with(f, &times);
    let s = &r.scenario;
    let (n, m) = (s.n(), s.m());
    let layout = TelemetryLayout { n, m };
    let p = &s.protocol;
    let g0 = s.spectra.g0;
    let mut worst: f64 = 0.0;
    for (t, tel) in &r.kept {
        let int_c = p.k1 * t + p.k2 * p.h * (p.t_prescribed / (p.t_prescribed - t)).ln();
        for (i, agent) in s.agents.iter().enumerate() {
            let rec = &tel[i * layout.len()..(i + 1) * layout.len()];
            for k in 0..n {
                let kk = s.k[(k, k)];
                let e0 = kk * (agent.d0[k] - agent.dhat0[k]);
                let exact = e0 * (s.q[(k, k)] * t - g0 * kk * kk * int_c).exp();
                let numeric = layout.w(rec)[k] - layout.what(rec)[k];
                // Relative to the initial error: the schedule keeps the absolute error of the
                // decaying mode level, so its relative error grows as the mode decays.
                worst = worst.max(((numeric - exact) / e0).abs());
            }
        }
    }
    worst
}

#[test]
fn disturbance_observer_matches_closed_form_at_fourth_order() {
    let coarse = disturbance_mismatch(1.0);
    let fine = disturbance_mismatch(0.5);
    assert!(coarse < 1e-6, "mismatch {coarse:e} of the initial error");
    let ratio = coarse / fine;
    assert!(
        (12.0..20.0).contains(&ratio),
        "mismatch ratio on halving: {ratio} (16 expected; {coarse:e} -> {fine:e})"
    );
}

#[test]
fn disturbance_estimate_reaches_round_off_early() {
    let r = run(paper());
    let late = r.rows.iter().find(|row| row.t >= 0.3).unwrap();
    assert!(
        late.disturbance_error < 1e-12,
        "{:e}",
        late.disturbance_error
    );
}

#[test]
fn asymptotic_baseline_is_far_from_consensus_at_t() {
    let pre = run(paper());
    let mut f = paper();
    f.protocol.kind = ProtocolKind::Asymptotic;
    let asym = run(f);
    let e3 = asym.at(3.0).e_yhat;
    let ratio = e3 / pre.t_minus().e_yhat;
    assert!(
        ratio >= 1e6,
        "asymptotic E_yhat(3) = {e3:e} is only {ratio:e} times the prescribed E_yhat(T-)"
    );
}

#[test]
fn consensus_is_not_held_after_t_for_the_paper_nonlinearity() {
    // docs/model.md §9: with μ back to 1 the even cos term and the unobserved x3 pull E back up.
    let r = run(paper());
    let max_after = r.after_t().iter().map(|row| row.e_yhat).fold(0.0, f64::max);
    assert!(max_after > 1e-2, "E_yhat after T stays at {max_after:e}");
}

#[test]
fn without_the_cos_term_consensus_holds_after_t() {
    let mut f = paper();
    f.dynamics.f[1] = "0".into();
    let r = run(f);
    let max_after = r.after_t().iter().map(|row| row.e_yhat).fold(0.0, f64::max);
    assert!(max_after < 1e-10, "E_yhat after T reaches {max_after:e}");
}

#[test]
fn conditions_of_the_paper_example() {
    let s = Scenario::from_file(paper()).unwrap();
    let table = ptbc_numerics::conditions::conditions(&s);
    let get = |id: &str| table.iter().find(|c| c.id == id).unwrap();
    for id in ["1", "2", "3b", "4a", "4b", "4c", "4d", "4e"] {
        assert!(get(id).holds, "condition {id} should hold: {:?}", get(id));
    }
    let k1 = get("3a");
    assert!(!k1.holds);
    let proof = k1.proof.as_ref().unwrap();
    assert_eq!(proof.verdict, "fails (proven)");
    assert!(proof.decided && k1.status() == "FAILS (proven)");
    let rho = &s.spectra.rho;
    let upper = rho.upper.unwrap();
    assert!(rho.lower <= 4.0 && (4.0..=4.01).contains(&upper), "{rho:?}");
    assert!(
        (s.spectra.rho.value - 4.0).abs() < 1e-6,
        "rho = {}",
        s.spectra.rho.value
    );
    assert!((k1.rhs - 28.125).abs() < 1e-5, "bound {}", k1.rhs);
    assert!(
        (s.spectra.g0 - 78.5997).abs() < 1e-4,
        "g0 = {}",
        s.spectra.g0
    );
    assert!((get("1").rhs - 2.219).abs() < 1e-3);
}

#[test]
fn clock_is_computed_from_indices_and_lands_on_checkpoints() {
    let s = Scenario::from_file(paper()).unwrap();
    let c = Clock::new(&s).unwrap();
    let e: Vec<ClockEntry> = c.cursor().map(|p| p.entry).collect();
    for w in e.windows(2) {
        assert!(w[1].t > w[0].t, "grid not increasing at {}", w[0].t);
    }
    let tm = c.t_minus_index();
    assert_eq!(e[tm].kind, ptbc_numerics::StepKind::Jump);
    assert_eq!(e[tm + 1].t, 3.0);
    assert_eq!(e.last().unwrap().t, 10.0);
    // Before T each step stays inside RK4's stability region for the observer's fastest mode.
    let limit = Scheme::Rk4.real_stability_limit();
    for x in e.iter().filter(|x| x.kind == ptbc_numerics::StepKind::Step) {
        let z = x.h * (c.stiffness_a * x.c.iter().copied().fold(0.0, f64::max) + c.stiffness_b);
        assert!(z < limit, "step at t = {} has |λh| = {z}", x.t);
    }
    // The near-T steps are tiny but well resolved in τ.
    let last_pre = &e[tm - 1];
    assert!(last_pre.h < 1e-12 && last_pre.h > 0.0);
    // Halving the step scale interleaves the grid: every coarse point is a fine point.
    let mut f = paper();
    f.solver.step_scale = Some(0.5);
    let fine = Clock::new(&Scenario::from_file(f).unwrap()).unwrap();
    let fine_t: Vec<f64> = fine.cursor().map(|p| p.entry.t).collect();
    let mut matched = 0;
    for x in &e {
        if fine_t
            .iter()
            .any(|&t| (t - x.t).abs() <= 1e-12 * (3.0 - x.t).abs().max(1e-300) || t == x.t)
        {
            matched += 1;
        }
    }
    assert!(
        matched as f64 >= 0.999 * e.len() as f64,
        "{matched} of {}",
        e.len()
    );
}

#[test]
fn explicit_initial_conditions_reproduce_the_seeded_run() {
    let a = run(paper());
    let text = a.scenario.resolved_toml();
    let explicit: ScenarioFile = toml::from_str(&text).unwrap();
    let b = run(explicit);
    assert_eq!(a.rows, b.rows);
}

#[test]
fn a_late_disturbance_is_estimated_before_t() {
    let mut f = paper();
    ptbc_numerics::scenario::apply_disturbance_overrides(
        &mut f,
        true,
        &["3@1.0=1,2,3,0".parse().unwrap()],
    );
    let r = run(f);
    assert!(r.t_minus().e_yhat <= 1e-9, "{:e}", r.t_minus().e_yhat);
    let before_onset = r
        .rows
        .iter()
        .filter(|x| x.t < 1.0)
        .map(|x| x.disturbance_error)
        .fold(0.0, f64::max);
    assert_eq!(before_onset, 0.0);
    let at_onset = r.at(1.0).disturbance_error;
    assert!(at_onset > 1.0, "{at_onset}");
    let late = r
        .rows
        .iter()
        .filter(|x| x.t > 2.0 && x.t < 3.0)
        .map(|x| x.disturbance_error)
        .fold(0.0, f64::max);
    assert!(late < 1e-6, "{late:e}");
}

/// Issue 15 part 4: with `protocol.after_T = "repeat"` every window of length T ends in
/// consensus, E_ŷ(t_k⁻) ≤ 1e-6·E_y(0) at t_k = 3, 6, 9; the state crosses each window end
/// unchanged; the first window is the `hold_k1` run up to T−, bit for bit.
#[test]
fn repeated_windows_reach_consensus_at_every_window_end() {
    let mut f = paper();
    f.protocol.after_t = Some("repeat".into());
    let r = run(f);
    let held = run(paper());
    let e_y0 = r.rows[0].e_y;
    let ends = r.clock.window_ends();
    assert_eq!(ends.len(), 3);
    for (k, &j) in (1u64..).zip(ends) {
        let (tm, start) = (&r.rows[j], &r.rows[j + 1]);
        assert_eq!(start.t, r.scenario.protocol.window_end(k));
        assert!(
            tm.e_yhat <= 1e-6 * e_y0,
            "window {k}: E_yhat(t_k-) = {:e}",
            tm.e_yhat
        );
        assert!(tm.e_y <= 1e-6 * e_y0, "window {k}: E_y = {:e}", tm.e_y);
        // The jump carries the state: the same E on both sides.
        assert_eq!((tm.e_yhat, tm.e_y), (start.e_yhat, start.e_y));
    }
    let first = ends[0];
    assert_eq!(held.clock.t_minus_index(), first);
    for (a, b) in r.rows[..=first].iter().zip(&held.rows[..=first]) {
        assert_eq!(
            [a.t, a.e_yhat, a.e_y, a.control_max].map(f64::to_bits),
            [b.t, b.e_yhat, b.e_y, b.control_max].map(f64::to_bits)
        );
    }
    // Between window ends the error returns (the paper's f, docs/model.md §9), so the report
    // at the ends is what shows the repeated consensus.
    let mid = r.at(5.0);
    assert!(mid.e_yhat > 1e-3, "{:e}", mid.e_yhat);
}
