//! Spectra of the scenario's matrices and graph, the observer gain g0, the Lipschitz constant ρ
//! of f, and the table of Theorem 1's sufficient conditions (docs/model.md §5). Sufficient, not
//! necessary: the table warns, it never stops a run.

use crate::expr::{Dynamics, ExprError};
use crate::graph::SignedGraph;
use nalgebra::{DMatrix, SymmetricEigen};
use serde::{Deserialize, Serialize};

/// Extreme eigenvalues of a symmetric matrix.
fn sym_extremes(m: &DMatrix<f64>) -> (f64, f64) {
    let ev = SymmetricEigen::new(m.clone()).eigenvalues;
    let lo = ev.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = ev.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    (lo, hi)
}

/// ρ = sup ‖∂f/∂x‖₂, over the box the initial states span.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RhoEstimate {
    pub value: f64,
    /// True when the Jacobian is constant, so one evaluation is the supremum.
    pub exact: bool,
    pub method: String,
    pub box_lo: Vec<f64>,
    pub box_hi: Vec<f64>,
}

/// Everything the gains, the step bound and the conditions need.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Spectra {
    pub laplacian_2: f64,
    pub laplacian_max: f64,
    pub cct_min: f64,
    pub cct_max: f64,
    pub ctc_max: f64,
    pub kkt_min: f64,
    pub ktk_max: f64,
    /// ‖Q‖₂.
    pub q_norm: f64,
    /// g0 = (λmin(CCᵀ) + λmax(L)²·λmax(CᵀC)) / (2·λmin(KKᵀ)); infinite when λmin(KKᵀ) = 0.
    pub g0: f64,
    /// λmax(KᵀK·Q + QᵀKᵀK − KᵀK): condition 2 holds when ≤ 0.
    pub observer_lmi_max: f64,
    pub rho: RhoEstimate,
}

impl Spectra {
    pub fn new(
        graph: &SignedGraph,
        dynamics: &Dynamics,
        c: &DMatrix<f64>,
        q: &DMatrix<f64>,
        k: &DMatrix<f64>,
        box_lo: &[f64],
        box_hi: &[f64],
    ) -> Result<Self, ExprError> {
        let (laplacian_2, laplacian_max) = graph.laplacian_spectrum();
        let (cct_min, cct_max) = sym_extremes(&(c * c.transpose()));
        let (_, ctc_max) = sym_extremes(&(c.transpose() * c));
        let (kkt_min, _) = sym_extremes(&(k * k.transpose()));
        let ktk = k.transpose() * k;
        let (_, ktk_max) = sym_extremes(&ktk);
        let q_norm = q.clone().svd(false, false).singular_values.max();
        let lmi = &ktk * q + q.transpose() * &ktk - &ktk;
        let (_, observer_lmi_max) = sym_extremes(&(0.5 * (&lmi + lmi.transpose())));
        // Round-off can make a PSD KKᵀ look slightly negative.
        let kkt_min = if kkt_min.abs() <= 1e-14 * ktk_max.max(1.0) {
            0.0
        } else {
            kkt_min
        };
        let g0 = if kkt_min > 0.0 {
            (cct_min + laplacian_max * laplacian_max * ctc_max) / (2.0 * kkt_min)
        } else {
            f64::INFINITY
        };
        let rho = estimate_rho(dynamics, box_lo, box_hi)?;
        Ok(Self {
            laplacian_2,
            laplacian_max,
            cct_min,
            cct_max,
            ctc_max,
            kkt_min,
            ktk_max,
            q_norm,
            g0,
            observer_lmi_max,
            rho,
        })
    }
}

/// ‖J‖₂ of the n×n row-major `j`: the square root of the largest eigenvalue of JᵀJ, found by
/// cyclic Jacobi rotations in `scratch` (n² long). Exact to round-off (relative error ~1e-15 for
/// the largest singular value), and without allocation: ρ's search evaluates it some 10⁵ times,
/// where a general SVD per point was most of a `ptbc simulate` of the paper example. NaN if
/// `j` has a non-finite entry (f = x1^1000 overflows on the box).
fn spectral_norm(j: &[f64], n: usize, scratch: &mut [f64]) -> f64 {
    if !j.iter().all(|v| v.is_finite()) {
        return f64::NAN;
    }
    let a = &mut scratch[..n * n];
    // A = JᵀJ, symmetric positive semi-definite.
    for r in 0..n {
        for c in r..n {
            let v: f64 = (0..n).map(|k| j[k * n + r] * j[k * n + c]).sum();
            a[r * n + c] = v;
            a[c * n + r] = v;
        }
    }
    for _sweep in 0..60 {
        let off: f64 = (0..n)
            .flat_map(|r| (r + 1..n).map(move |c| (r, c)))
            .map(|(r, c)| a[r * n + c] * a[r * n + c])
            .sum();
        let diag: f64 = (0..n).map(|r| a[r * n + r] * a[r * n + r]).sum();
        if off <= diag * 1e-32 || off == 0.0 {
            break;
        }
        for p in 0..n {
            for q in p + 1..n {
                let apq = a[p * n + q];
                if apq == 0.0 {
                    continue;
                }
                let tau = (a[q * n + q] - a[p * n + p]) / (2.0 * apq);
                let t = tau.signum() / (tau.abs() + (1.0 + tau * tau).sqrt());
                let t = if tau == 0.0 { 1.0 } else { t };
                let c = 1.0 / (1.0 + t * t).sqrt();
                let sn = t * c;
                // A ← RᵀAR with the rotation in the (p, q) plane.
                for k in 0..n {
                    let akp = a[k * n + p];
                    let akq = a[k * n + q];
                    a[k * n + p] = c * akp - sn * akq;
                    a[k * n + q] = sn * akp + c * akq;
                }
                for k in 0..n {
                    let apk = a[p * n + k];
                    let aqk = a[q * n + k];
                    a[p * n + k] = c * apk - sn * aqk;
                    a[q * n + k] = sn * apk + c * aqk;
                }
            }
        }
    }
    (0..n).map(|r| a[r * n + r]).fold(0.0f64, f64::max).sqrt()
}

/// Sup of ‖J(x)‖₂ over the box: a grid (or seeded random points when n is large), then a
/// pattern search from the best points. A lower bound of the supremum unless J is constant.
fn estimate_rho(dynamics: &Dynamics, lo: &[f64], hi: &[f64]) -> Result<RhoEstimate, ExprError> {
    let jac = dynamics.jacobian()?;
    let n = jac.dim();
    let mut buf = vec![0.0; n * n];
    let mut scratch = vec![0.0; n * n];
    let mut norm_at = |x: &[f64]| {
        jac.eval(x, &mut buf);
        let v = spectral_norm(&buf, n, &mut scratch);
        if v.is_finite() { v } else { 0.0 }
    };
    if jac.is_constant() {
        let centre: Vec<f64> = lo.iter().zip(hi).map(|(a, b)| 0.5 * (a + b)).collect();
        return Ok(RhoEstimate {
            value: norm_at(&centre),
            exact: true,
            method: "constant Jacobian: exact".into(),
            box_lo: lo.to_vec(),
            box_hi: hi.to_vec(),
        });
    }
    const BUDGET: usize = 20_000;
    let per_axis = {
        let mut g = 3usize;
        while (g + 2).checked_pow(n as u32).is_some_and(|c| c <= BUDGET) {
            g += 2;
        }
        g
    };
    let grid = per_axis.checked_pow(n as u32).is_some_and(|c| c <= BUDGET);
    let mut samples: Vec<(f64, Vec<f64>)> = Vec::new();
    let at = |idx: &[usize]| -> Vec<f64> {
        idx.iter()
            .enumerate()
            .map(|(d, &i)| lo[d] + (hi[d] - lo[d]) * i as f64 / (per_axis - 1) as f64)
            .collect()
    };
    if grid {
        let mut idx = vec![0usize; n];
        loop {
            let x = at(&idx);
            samples.push((norm_at(&x), x));
            let mut d = 0;
            while d < n {
                idx[d] += 1;
                if idx[d] < per_axis {
                    break;
                }
                idx[d] = 0;
                d += 1;
            }
            if d == n {
                break;
            }
        }
    } else {
        let mut rng = crate::scenario::SplitMix64::new(0x5EED);
        for _ in 0..BUDGET {
            let x: Vec<f64> = (0..n).map(|d| rng.uniform(lo[d], hi[d])).collect();
            samples.push((norm_at(&x), x));
        }
    }
    samples.sort_by(|a, b| b.0.total_cmp(&a.0));
    samples.truncate(8);
    let mut best = samples.first().map_or(0.0, |s| s.0);
    for (mut value, mut x) in samples {
        let mut step: Vec<f64> = (0..n)
            .map(|d| (hi[d] - lo[d]) / (per_axis.max(2) - 1) as f64)
            .collect();
        let floor: Vec<f64> = (0..n).map(|d| (hi[d] - lo[d]).max(1.0) * 1e-12).collect();
        for _ in 0..20_000 {
            let mut improved = false;
            for d in 0..n {
                for dir in [1.0, -1.0] {
                    let mut y = x.clone();
                    y[d] = (y[d] + dir * step[d]).clamp(lo[d], hi[d]);
                    let v = norm_at(&y);
                    if v > value {
                        value = v;
                        x = y;
                        improved = true;
                    }
                }
            }
            if !improved {
                step.iter_mut().for_each(|s| *s *= 0.5);
                if step.iter().zip(&floor).all(|(s, f)| s < f) {
                    break;
                }
            }
        }
        best = best.max(value);
    }
    Ok(RhoEstimate {
        value: best,
        exact: false,
        method: if grid {
            format!("estimate: {per_axis}^{n} grid over the box, then pattern search")
        } else {
            format!("estimate: {BUDGET} seeded random points in the box, then pattern search")
        },
        box_lo: lo.to_vec(),
        box_hi: hi.to_vec(),
    })
}

/// One row of the conditions table.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Condition {
    pub id: String,
    pub statement: String,
    pub lhs: f64,
    pub relation: String,
    pub rhs: f64,
    pub holds: bool,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub note: Option<String>,
}

impl Condition {
    /// `sufficient condition 3a fails (k1 > …: 3.4 > 28.125 is false)`; `None` when it holds.
    pub fn failure(&self) -> Option<String> {
        let num = |v: f64| {
            if v == 0.0 || (1e-3..1e6).contains(&v.abs()) {
                let s = format!("{v:.4}");
                s.trim_end_matches('0').trim_end_matches('.').to_string()
            } else {
                format!("{v:.3e}")
            }
        };
        (!self.holds).then(|| {
            format!(
                "sufficient condition {} fails ({}: {} {} {} is false)",
                self.id,
                self.statement,
                num(self.lhs),
                self.relation,
                num(self.rhs)
            )
        })
    }

    /// [`Self::failure`] and what it means for a run, in one sentence (summary.json's notes).
    pub fn failure_note(&self) -> Option<String> {
        self.failure().map(|f| {
            format!("{f}; convergence is not guaranteed by Theorem 1, the run shows what happens")
        })
    }
}

/// Theorem 1's sufficient conditions for a validated scenario.
pub fn conditions(s: &crate::scenario::Scenario) -> Vec<Condition> {
    let sp = &s.spectra;
    let p = &s.protocol;
    let disturbed = s.any_disturbance();
    let mut out = Vec::new();
    let alpha_bound = (sp.cct_max + sp.cct_min) / (2.0 * sp.laplacian_2);
    out.push(Condition {
        id: "1".into(),
        statement: "alpha >= (λmax(CCᵀ) + λmin(CCᵀ)) / (2·λ2(L))".into(),
        lhs: p.alpha,
        relation: ">=".into(),
        rhs: alpha_bound,
        holds: p.alpha >= alpha_bound,
        note: None,
    });
    let tol = 1e-12 * sp.ktk_max.max(1.0);
    out.push(Condition {
        id: "2".into(),
        statement: "λmax(KᵀK·Q + QᵀKᵀK − KᵀK) <= 0  (KᵀK·Q + QᵀKᵀK ≼ KᵀK)".into(),
        lhs: sp.observer_lmi_max,
        relation: "<=".into(),
        rhs: 0.0,
        holds: sp.observer_lmi_max <= tol,
        note: None,
    });
    let (numer, case) = if disturbed {
        (2.0, "σ = 1")
    } else {
        (1.0, "σ = 0")
    };
    let rho = sp.rho.value;
    let k1_bound = (numer + rho * rho) / sp.cct_min;
    let rho_note = format!(
        "ρ = {rho} ({}); {case}. Needs ρ ≤ {:.4} for k1 = {} to meet it",
        if sp.rho.exact {
            "exact"
        } else {
            &sp.rho.method
        },
        (p.k1 * sp.cct_min - numer).max(0.0).sqrt(),
        p.k1
    );
    out.push(Condition {
        id: "3a".into(),
        statement: format!("k1 > ({numer} + ρ²) / λmin(CCᵀ)"),
        lhs: p.k1,
        relation: ">".into(),
        rhs: k1_bound,
        holds: p.k1 > k1_bound,
        note: Some(rho_note),
    });
    out.push(Condition {
        id: "3b".into(),
        statement: "k2 > 0".into(),
        lhs: p.k2,
        relation: ">".into(),
        rhs: 0.0,
        holds: p.k2 > 0.0,
        note: None,
    });
    let simple = |id: &str, statement: &str, lhs: f64, rhs: f64| Condition {
        id: id.into(),
        statement: statement.into(),
        lhs,
        relation: ">".into(),
        rhs,
        holds: lhs > rhs,
        note: None,
    };
    out.push(simple("4a", "h > 2", p.h, 2.0));
    out.push(simple("4b", "T > 0", p.t_prescribed, 0.0));
    out.push(simple(
        "4c",
        "λ2(L) > 0 (graph connected)",
        sp.laplacian_2,
        1e-12,
    ));
    out.push(simple(
        "4d",
        "λmin(CCᵀ) > 0 (C full row rank)",
        sp.cct_min,
        0.0,
    ));
    out.push(simple("4e", "λmin(KKᵀ) > 0", sp.kkt_min, 0.0));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spectral_norm_matches_an_svd() {
        let mut rng = crate::scenario::SplitMix64::new(7);
        for n in 1..=9 {
            for trial in 0..50 {
                let mut j: Vec<f64> = (0..n * n).map(|_| rng.uniform(-3.0, 3.0)).collect();
                if trial == 0 {
                    // Rank one and a zero matrix: degenerate spectra.
                    let u: Vec<f64> = (0..n).map(|_| rng.uniform(-1.0, 1.0)).collect();
                    j = (0..n * n).map(|k| u[k / n] * u[k % n]).collect();
                } else if trial == 1 {
                    j.fill(0.0);
                }
                let want = DMatrix::from_row_slice(n, n, &j)
                    .svd(false, false)
                    .singular_values
                    .max();
                let mut scratch = vec![0.0; n * n];
                let got = spectral_norm(&j, n, &mut scratch);
                assert!(
                    (got - want).abs() <= 1e-12 * want.max(1e-300),
                    "n = {n}, trial {trial}: {got} vs {want}"
                );
            }
        }
        let mut scratch = [0.0; 4];
        assert!(spectral_norm(&[1.0, f64::INFINITY, 0.0, 1.0], 2, &mut scratch).is_nan());
    }
}
