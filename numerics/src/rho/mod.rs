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

#[cfg(test)]
mod tests {
    use super::*;

    fn rho_of(f: &[String], lo: f64, hi: f64) -> RhoEstimate {
        let d = Dynamics::compile(f).unwrap();
        let n = f.len();
        estimate_rho(&d, &vec![lo; n], &vec![hi; n]).unwrap()
    }

    fn strings(f: &[&str]) -> Vec<String> {
        f.iter().map(|s| s.to_string()).collect()
    }

    #[test]
    fn paper_dynamics_bounds_enclose_4() {
        let r = rho_of(
            &strings(&["0.5*sin(x2)", "0.2*cos(x3)", "2*sin(2*x1)"]),
            -10.0,
            10.0,
        );
        let upper = r.upper.unwrap();
        assert!(r.lower <= 4.0 && (4.0..=4.01).contains(&upper), "{r:?}");
        assert!(r.lower >= 4.0 * (1.0 - 1e-12), "{r:?}");
        assert_eq!(r.value, 4.0);
    }

    /// f_i = x_i/2 + sin(x_{i+1}), cyclic: J = I/2 + diag(cos x_{i+1})·P. ‖J‖₂ ≤ 1/2 + 1, with
    /// equality at x = 0 where J = I/2 + P is normal with eigenvalue 3/2 at the vector of ones.
    #[test]
    fn a_known_rho_at_n_16() {
        let n = 16;
        let f: Vec<String> = (0..n)
            .map(|i| format!("0.5*x{} + sin(x{})", i + 1, (i + 1) % n + 1))
            .collect();
        let r = rho_of(&f, -1.0, 1.0);
        let upper = r.upper.unwrap();
        assert!(r.lower <= 1.5 && 1.5 <= upper, "{r:?}");
        assert!(upper <= 1.5 * (1.0 + 1e-12), "{r:?}");
        assert!(r.lower >= 1.5 * (1.0 - 1e-3), "{r:?}");
    }

    /// J = [[cos x1, −sin x2], [sin x1, cos x2]]: ‖J‖₂² = 1 + |sin(x1 − x2)|, so ρ = √2 on a
    /// box reaching x1 − x2 = π/2; the entries' magnitudes alone give 2, bisection gets within 3 %
    /// (1.447 in the budget of 2000 boxes).
    #[test]
    fn bisection_sees_through_cancellation() {
        let r = rho_of(
            &strings(&["sin(x1) + cos(x2)", "sin(x2) - cos(x1)"]),
            -2.0,
            2.0,
        );
        let upper = r.upper.unwrap();
        let s2 = 2f64.sqrt();
        assert!(r.lower <= s2 && s2 <= upper, "{r:?}");
        assert!(upper <= 1.46, "{r:?}");
        assert!(r.lower >= s2 * (1.0 - 1e-6), "{r:?}");
    }

    #[test]
    fn leaving_the_domain_gives_no_finite_bound() {
        let r = rho_of(&strings(&["ln(x1)"]), -1.0, 1.0);
        assert_eq!(r.upper, None, "{r:?}");
        let r = rho_of(&strings(&["2*x2 - x1", "3*x1"]), -1.0, 1.0);
        assert!(r.exact);
        let upper = r.upper.unwrap();
        assert!(r.lower <= r.value && r.value <= upper, "{r:?}");
        assert!(upper <= r.value * (1.0 + 1e-12), "{r:?}");
    }
}
