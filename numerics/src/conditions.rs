//! The table of Theorem 1's sufficient conditions (docs/model.md §5), from a validated scenario
//! and its spectra. Sufficient, not necessary: the table warns, it never stops a run.

use crate::scenario::Scenario;
use serde::{Deserialize, Serialize};

/// One row of the conditions table.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Condition {
    /// The condition's number in docs/model.md §5 (`1`, `3a`, …).
    pub id: String,
    /// The condition as text.
    pub statement: String,
    /// Its left-hand side for this scenario.
    pub lhs: f64,
    /// `>`, `>=` or `<=`.
    pub relation: String,
    /// Its right-hand side.
    pub rhs: f64,
    /// Whether it holds.
    pub holds: bool,
    /// How the sides were found, or what would make it hold.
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
pub fn conditions(s: &Scenario) -> Vec<Condition> {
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
        "ρ = {rho} ({}{}); {case}. Needs ρ ≤ {:.4} for k1 = {} to meet it",
        if sp.rho.exact {
            "exact"
        } else {
            &sp.rho.method
        },
        sp.rho_agent
            .map(|i| format!(", the largest ρ_i, of agent {i}'s own f"))
            .unwrap_or_default(),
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
    let epochs = epoch_conditions(s, &out);
    out.extend(epochs);
    out
}

/// Conditions 1 and 4c for every topology epoch when edges switch (docs/model.md §11.1), as
/// rows `1@eK` and `4c@eK`: indications per epoch, since Theorem 1 assumes one fixed connected
/// graph; a disconnected epoch is reported (λ2 = 0), not refused. Empty without switching.
fn epoch_conditions(s: &Scenario, conds: &[Condition]) -> Vec<Condition> {
    if s.links.switch_instants().is_empty() {
        return Vec::new();
    }
    let sp = &s.spectra;
    let n_edges = s.graph.edges().len();
    let mut out = Vec::new();
    for (k, e) in s.links.epochs().iter().enumerate() {
        let lambda2 = s.graph.lambda2_of(&e.active);
        let active = e.active.iter().filter(|&&a| a).count();
        let note = format!(
            "epoch {} [{}, {}): {active} of {n_edges} edges active{}",
            k + 1,
            e.start,
            e.end,
            if lambda2 > 0.0 {
                ""
            } else {
                ", graph disconnected (reported, not refused)"
            }
        );
        for c in conds.iter().filter(|c| c.id == "1" || c.id == "4c") {
            let mut row = c.clone();
            row.id = format!("{}@e{}", c.id, k + 1);
            if c.id == "1" {
                row.rhs = (sp.cct_max + sp.cct_min) / (2.0 * lambda2);
                row.holds = row.lhs >= row.rhs;
            } else {
                row.lhs = lambda2;
                row.holds = row.lhs > row.rhs;
            }
            row.note = Some(note.clone());
            out.push(row);
        }
    }
    out
}
