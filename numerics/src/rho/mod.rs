//! ρ = sup ‖∂f/∂x‖₂ over the box the initial states span (docs/model.md §5): a sampled estimate
//! (the number the clock's step bound and condition 3a's printed bound use, as before), a
//! rigorous lower bound at the best sampled point, and a rigorous upper bound from interval
//! arithmetic on the symbolic Jacobian, refined by bisection of the box.

mod bound;
mod sample;

use crate::expr::{Dynamics, ExprError};
use crate::interval::Interval;
use serde::{Deserialize, Serialize};

/// The bounds are taken as met when upper ≤ lower·(1 + CLOSE_RTOL); sampling and bisection stop
/// there.
pub const CLOSE_RTOL: f64 = 1e-6;

/// ρ = sup ‖∂f/∂x‖₂, over the box the initial states span.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RhoEstimate {
    /// ρ as estimated: the largest ‖J(x)‖₂ found at sampled points (exact when `exact`).
    pub value: f64,
    /// True when the Jacobian is constant, so one evaluation is the supremum.
    pub exact: bool,
    /// How `value` was found.
    pub method: String,
    /// A proven lower bound of ρ: ‖J(x)v‖/‖v‖ at the best point, in interval arithmetic.
    #[serde(default)]
    pub lower: f64,
    /// A proven upper bound of ρ over the box; `None` when no finite one was found (f leaves
    /// its domain on the box, or the bound overflows).
    #[serde(default)]
    pub upper: Option<f64>,
    /// How `upper` was found.
    #[serde(default)]
    pub bound_method: String,
    /// Lower corner of the box.
    pub box_lo: Vec<f64>,
    /// Upper corner of the box.
    pub box_hi: Vec<f64>,
}

/// ρ of `dynamics` over the box [lo, hi].
pub fn estimate_rho(dynamics: &Dynamics, lo: &[f64], hi: &[f64]) -> Result<RhoEstimate, ExprError> {
    let jac = dynamics.jacobian()?;
    let n = jac.dim();
    let root: Vec<Interval> = lo
        .iter()
        .zip(hi)
        .map(|(&a, &b)| Interval::new(a, b))
        .collect();
    let finite = |u: f64| u.is_finite().then_some(u);
    if jac.is_constant() {
        let centre: Vec<f64> = lo.iter().zip(hi).map(|(a, b)| 0.5 * (a + b)).collect();
        let mut j = vec![0.0; n * n];
        jac.eval(&centre, &mut j);
        let mut scratch = vec![0.0; n * n];
        let value = sample::spectral_norm(&j, n, &mut scratch);
        return Ok(RhoEstimate {
            value: if value.is_finite() { value } else { 0.0 },
            exact: true,
            method: "constant Jacobian: exact".into(),
            lower: bound::lower_at(&jac, &centre),
            upper: finite(bound::point_norm_upper(&j, n)),
            bound_method: "constant Jacobian: rotated by its SVD and enclosed".into(),
            box_lo: lo.to_vec(),
            box_hi: hi.to_vec(),
        });
    }
    let mut whole = vec![Interval::point(0.0); n * n];
    jac.eval_interval(&root, &mut whole);
    let first_upper = bound::interval_norm_upper(&whole, n, 0.0);
    let sampled = sample::sample(&jac, lo, hi, first_upper);
    let lower = (bound::lower_at(&jac, &sampled.at), sampled.at.clone());
    let refined = bound::refine(&jac, &root, lower, bound::box_budget(n));
    let value = sampled.value.max(refined.sampled.0);
    let bound_method = format!(
        "interval enclosure of the Jacobian, {} sub-box{}; {}",
        refined.boxes,
        if refined.boxes == 1 { "" } else { "es" },
        if refined.closed {
            format!("met the lower bound to {CLOSE_RTOL:e} relative")
        } else {
            format!("budget of {} boxes spent", bound::box_budget(n))
        }
    );
    Ok(RhoEstimate {
        value,
        exact: false,
        method: sampled.method,
        lower: refined.lower.0,
        upper: finite(refined.upper),
        bound_method,
        box_lo: lo.to_vec(),
        box_hi: hi.to_vec(),
    })
}
