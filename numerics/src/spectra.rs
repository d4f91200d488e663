//! Spectra of a scenario's matrices and graph, the observer gain g0 and the Lipschitz constant ρ
//! of f (docs/model.md §5): the numbers the gains, the step bound of the clock and the
//! conditions table are computed from.

use crate::expr::{Dynamics, ExprError};
use crate::graph::SignedGraph;
use crate::rng::SplitMix64;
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
    /// ρ.
    pub value: f64,
    /// True when the Jacobian is constant, so one evaluation is the supremum.
    pub exact: bool,
    /// How it was found.
    pub method: String,
    /// Lower corner of the box.
    pub box_lo: Vec<f64>,
    /// Upper corner of the box.
    pub box_hi: Vec<f64>,
}

/// Everything the gains, the step bound and the conditions need.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Spectra {
    /// λ2(L), the algebraic connectivity.
    pub laplacian_2: f64,
    /// λmax(L).
    pub laplacian_max: f64,
    /// λmin(CCᵀ).
    pub cct_min: f64,
    /// λmax(CCᵀ).
    pub cct_max: f64,
    /// λmax(CᵀC).
    pub ctc_max: f64,
    /// λmin(KKᵀ), 0 when it is at round-off level.
    pub kkt_min: f64,
    /// λmax(KᵀK).
    pub ktk_max: f64,
    /// ‖Q‖₂.
    pub q_norm: f64,
    /// g0 = (λmin(CCᵀ) + λmax(L)²·λmax(CᵀC)) / (2·λmin(KKᵀ)); infinite when λmin(KKᵀ) = 0.
    pub g0: f64,
    /// λmax(KᵀK·Q + QᵀKᵀK − KᵀK): condition 2 holds when ≤ 0.
    pub observer_lmi_max: f64,
    /// The Lipschitz constant of f over the initial states' box (the largest of the agents'
    /// when some have their own f).
    pub rho: RhoEstimate,
    /// The agent (1-based) whose own f gives ρ; `None` when it is `dynamics.f`'s. (Always
    /// written: spectra also travel in bincode, which cannot skip fields.)
    #[serde(default)]
    pub rho_agent: Option<usize>,
}

impl Spectra {
    /// The spectra of a validated graph and model, with ρ over the box [box_lo, box_hi].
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
            rho_agent: None,
        })
    }

    /// ρ = max(ρ, ρ_i) for agent `agent`'s own f over the same box (docs/model.md §11.2).
    pub fn raise_rho(
        &mut self,
        dynamics: &Dynamics,
        agent: usize,
        box_lo: &[f64],
        box_hi: &[f64],
    ) -> Result<(), ExprError> {
        let rho = estimate_rho(dynamics, box_lo, box_hi)?;
        if rho.value > self.rho.value {
            self.rho = rho;
            self.rho_agent = Some(agent);
        }
        Ok(())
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
        let mut rng = SplitMix64::new(0x5EED);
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spectral_norm_matches_an_svd() {
        let mut rng = SplitMix64::new(7);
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
