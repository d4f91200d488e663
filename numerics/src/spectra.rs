//! Spectra of a scenario's matrices and graph, the observer gain g0 and the Lipschitz constant ρ
//! of f (docs/model.md §5): the numbers the gains, the step bound of the clock and the
//! conditions table are computed from.

use crate::expr::{Dynamics, ExprError};
use crate::graph::SignedGraph;
pub use crate::rho::RhoEstimate;
use crate::rho::estimate_rho;
use nalgebra::{DMatrix, SymmetricEigen};
use serde::{Deserialize, Serialize};

/// Extreme eigenvalues of a symmetric matrix.
fn sym_extremes(m: &DMatrix<f64>) -> (f64, f64) {
    let ev = SymmetricEigen::new(m.clone()).eigenvalues;
    let lo = ev.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = ev.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    (lo, hi)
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
        // ρ = max_i ρ_i, so its proven bounds are the largest of the agents' bounds: the
        // largest lower bound, and the largest upper bound (none when any agent has none).
        let lower = self.rho.lower.max(rho.lower);
        let upper = match (self.rho.upper, rho.upper) {
            (Some(a), Some(b)) => Some(a.max(b)),
            _ => None,
        };
        if rho.value > self.rho.value {
            self.rho = rho;
            self.rho_agent = Some(agent);
        }
        self.rho.lower = lower;
        self.rho.upper = upper;
        Ok(())
    }
}
