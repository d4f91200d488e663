//! Validation of `[solver]`: the step schedule's settings, the run's length and its checkpoints.

use super::checks::check_finite;
use super::error::{ScenarioErrorKind, invalid};
use super::file::{ProtocolKind, SolverSection};
use super::limits::MAX_STEPS_LIMIT;
use super::model::{Protocol, Solver, StepChoice};

/// The solver settings of `[solver]` for the validated protocol `p`.
pub(super) fn validate_solver(
    s: &SolverSection,
    p: &Protocol,
) -> Result<Solver, ScenarioErrorKind> {
    for (name, v) in [
        ("solver.tau_max", s.tau_max),
        ("solver.tolerance", s.tolerance),
        ("solver.stability_fraction", s.stability_fraction),
        ("solver.start_fraction", s.start_fraction),
        ("solver.t_end", s.t_end),
        ("solver.record_interval", s.record_interval),
    ] {
        check_finite(name, v)?;
    }
    if s.t_end <= p.t0 {
        return Err(invalid(
            "solver.t_end",
            format!(
                "{} ≤ t0 = {}: the run must end after it starts",
                s.t_end, p.t0
            ),
        ));
    }
    check_tau_max(s, p)?;
    // A repeated window that the run ends inside its skipped last ε would have no end.
    if p.repeats()
        && let Some((_, end)) = p.skipped_gap(s.t_end, gap(s, p))
    {
        return Err(invalid(
            "solver.t_end",
            skipped_message(s.t_end, gap(s, p), end, p),
        ));
    }
    check_steps(s)?;
    if s.record_interval <= 0.0 {
        return Err(invalid(
            "solver.record_interval",
            format!("{} ≤ 0", s.record_interval),
        ));
    }
    if s.max_steps == 0 {
        return Err(invalid(
            "solver.max_steps",
            "0: the run needs at least one step",
        ));
    }
    if s.max_steps > MAX_STEPS_LIMIT {
        return Err(invalid(
            "solver.max_steps",
            format!(
                "{} is beyond what ptbc supports ({MAX_STEPS_LIMIT}): it bounds the grid points of \
                 one run (the clock is walked as the run goes), and {MAX_STEPS_LIMIT} already \
                 means hours of run and a metrics.csv of about {} GB (100 bytes a grid point)",
                s.max_steps,
                MAX_STEPS_LIMIT / 10_000_000
            ),
        ));
    }
    let (step_scale, step_choice) = match s.step_scale {
        Some(v) => (v, StepChoice::Given),
        // The first scale tried: the default steps, or less where twice them (the error
        // estimate's coarse pass) would leave the stability region.
        None => (1f64.min(0.5 / s.stability_fraction), StepChoice::Unchosen),
    };
    let post_t_step_scale = check_post_t_step_scale(s, p)?.unwrap_or(step_scale);
    Ok(Solver {
        scheme: s.scheme,
        tau_max: s.tau_max,
        step_scale,
        post_t_step_scale,
        tolerance: s.tolerance,
        step_choice,
        step_stop: None,
        stability_fraction: s.stability_fraction,
        start_fraction: s.start_fraction,
        dtau: s.dtau,
        dt: s.dt,
        t_end: s.t_end,
        record_interval: s.record_interval,
        checkpoints: checkpoints(s, p)?,
        max_steps: s.max_steps,
    })
}

/// ε = T·e^{−τ_max} of the file's values (see [`super::pre_t_gap`]).
fn gap(s: &SolverSection, p: &Protocol) -> f64 {
    p.t_prescribed * (-s.tau_max).exp()
}

/// τ_max > 0, and T − ε distinct from T in double precision.
fn check_tau_max(s: &SolverSection, p: &Protocol) -> Result<(), ScenarioErrorKind> {
    if s.tau_max <= 0.0 {
        return Err(invalid("solver.tau_max", format!("{} ≤ 0", s.tau_max)));
    }
    let eps = gap(s, p);
    let t_star = p.t_star();
    // Repeated windows end up to the one after t_end: ε must stay resolvable at the last.
    let t_far = if p.repeats() {
        t_star.abs().max(s.t_end.abs() + p.t_prescribed)
    } else {
        t_star.abs()
    };
    if p.kind == ProtocolKind::Prescribed
        && !(t_star - eps < t_star && eps > 64.0 * f64::EPSILON * t_far.max(p.t_prescribed))
    {
        return Err(invalid(
            "solver.tau_max",
            format!(
                "{}: T − ε = T − {eps:e} is too close to T for double precision; use at most {:.0}",
                s.tau_max,
                (p.t_prescribed / (64.0 * f64::EPSILON * t_far.max(p.t_prescribed)))
                    .ln()
                    .floor()
            ),
        ));
    }
    Ok(())
}

/// The tolerance, the step scale, the stability fractions and fixed steps.
fn check_steps(s: &SolverSection) -> Result<(), ScenarioErrorKind> {
    if !(s.tolerance >= MIN_TOLERANCE && s.tolerance < 1.0) {
        return Err(invalid(
            "solver.tolerance",
            format!(
                "{} is outside [{MIN_TOLERANCE:e}, 1): a relative error below that is round-off's",
                s.tolerance
            ),
        ));
    }
    if let Some(scale) = s.step_scale {
        check_step_scale("solver.step_scale", scale, s.stability_fraction)?;
    }
    if !(s.stability_fraction > 0.0 && s.stability_fraction <= 1.0) {
        return Err(invalid(
            "solver.stability_fraction",
            format!("{} is outside (0, 1]", s.stability_fraction),
        ));
    }
    if !(s.start_fraction > 0.0 && s.start_fraction <= s.stability_fraction) {
        return Err(invalid(
            "solver.start_fraction",
            format!(
                "{} is outside (0, stability_fraction = {}]",
                s.start_fraction, s.stability_fraction
            ),
        ));
    }
    for (name, v) in [("solver.dtau", s.dtau), ("solver.dt", s.dt)] {
        if let Some(v) = v {
            check_finite(name, v)?;
            if v <= 0.0 {
                return Err(invalid(name, format!("{v} ≤ 0: a step must be positive")));
            }
        }
    }
    Ok(())
}

/// A given `solver.post_T_step_scale`: with `step_scale`, for a protocol with a segment after
/// T, and inside the stability region as `step_scale` must be.
fn check_post_t_step_scale(
    s: &SolverSection,
    p: &Protocol,
) -> Result<Option<f64>, ScenarioErrorKind> {
    const KEY: &str = "solver.post_T_step_scale";
    let Some(scale) = s.post_t_step_scale else {
        return Ok(None);
    };
    if s.step_scale.is_none() {
        return Err(invalid(
            KEY,
            "given without solver.step_scale: the scale before T must be given with it (or \
             neither, and the tolerance chooses both)",
        ));
    }
    if p.kind != ProtocolKind::Prescribed || p.repeats() {
        return Err(invalid(
            KEY,
            "this protocol has no segment after T (asymptotic: one segment of constant c; \
             after_T = \"repeat\": one window after another); use solver.step_scale",
        ));
    }
    check_step_scale(KEY, scale, s.stability_fraction)?;
    Ok(Some(scale))
}

/// The smallest `solver.tolerance`: a few hundred ε, where the estimate meets its round-off
/// floor.
const MIN_TOLERANCE: f64 = 1e-13;

/// A given step scale (of the key `key`): positive and inside the stability region.
fn check_step_scale(
    key: &'static str,
    scale: f64,
    stability_fraction: f64,
) -> Result<(), ScenarioErrorKind> {
    check_finite(key, scale)?;
    if scale <= 0.0 {
        return Err(invalid(key, format!("{scale} ≤ 0")));
    }
    if scale * stability_fraction > 1.0 {
        return Err(invalid(
            key,
            format!(
                "{scale} × stability_fraction = {} > 1: the derived steps would put the stiffest \
                 mode outside the scheme's stability region; use at most {}",
                scale * stability_fraction,
                1.0 / stability_fraction
            ),
        ));
    }
    Ok(())
}

/// The checkpoints inside (t0, t_end] and outside the skipped last ε before T, sorted, without
/// duplicates.
fn checkpoints(s: &SolverSection, p: &Protocol) -> Result<Vec<f64>, ScenarioErrorKind> {
    let eps = gap(s, p);
    let mut checkpoints = Vec::with_capacity(s.checkpoints.len());
    for (k, &t) in s.checkpoints.iter().enumerate() {
        let field = format!("solver.checkpoints[{k}]");
        check_finite(&field, t)?;
        if t <= p.t0 || t > s.t_end {
            return Err(invalid(
                field,
                format!(
                    "{t} is outside the run (t0, t_end] = ({}, {}]",
                    p.t0, s.t_end
                ),
            ));
        }
        if let Some(gap) = p.skipped_gap(t, eps) {
            return Err(invalid(field, skipped_message(t, eps, gap.1, p)));
        }
        checkpoints.push(t);
    }
    checkpoints.sort_by(f64::total_cmp);
    checkpoints.dedup();
    Ok(checkpoints)
}

/// Why an instant at `t` in the skipped interval before `end` (a window end) is refused.
pub(super) fn skipped_message(t: f64, eps: f64, end: f64, p: &Protocol) -> String {
    if p.repeats() {
        format!(
            "{t} falls in the last ε = {eps:e} s before the window end t0 + kT = {end}, which the \
             clock skips (protocol.after_T = \"repeat\")"
        )
    } else {
        format!("{t} falls in the last ε = {eps:e} s before T, which the clock skips")
    }
}
