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
    /// For a condition on ρ (3a): whether ρ's proven bounds decide it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub proof: Option<Proof>,
}

/// A condition on ρ decided (or not) by ρ's proven bounds (docs/model.md §5).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Proof {
    /// `holds (proven)`, `fails (proven)` or `undecided (ρ in [lo, hi])`.
    pub verdict: String,
    /// Whether the verdict is proven either way.
    pub decided: bool,
    /// The proven lower bound of ρ.
    pub rho_lower: f64,
    /// The proven upper bound of ρ; `None` when no finite one was found.
    pub rho_upper: Option<f64>,
    /// The right-hand side with ρ at its lower bound and at its upper bound.
    pub rhs_range: (f64, Option<f64>),
}

/// How the tables print a number.
fn num(v: f64) -> String {
    if v == 0.0 || (1e-3..1e6).contains(&v.abs()) {
        let s = format!("{v:.4}");
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        format!("{v:.3e}")
    }
}

/// `[lo, hi]` in full precision (a rounded print of two close bounds would claim more than they
/// prove), with `∞` for an unbounded end.
pub fn range_text(lo: f64, hi: Option<f64>) -> String {
    match hi {
        Some(h) => format!("[{lo}, {h}]"),
        None => format!("[{lo}, ∞)"),
    }
}

impl Condition {
    /// Whether the condition is undecided (ρ's bounds straddle its threshold).
    pub fn undecided(&self) -> bool {
        self.proof.as_ref().is_some_and(|p| !p.decided)
    }
}

impl Condition {
    /// `sufficient condition 3a fails (k1 > …: 3.4 > 28.125 is false)`, or `… is undecided (…)`
    /// when ρ's bounds do not decide it; `None` when it holds.
    pub fn failure(&self) -> Option<String> {
        if let Some(p) = self.proof.as_ref().filter(|p| !p.decided) {
            return Some(format!(
                "sufficient condition {} is undecided ({}: {} {} {}, ρ in {})",
                self.id,
                self.statement,
                num(self.lhs),
                self.relation,
                range_text(p.rhs_range.0, p.rhs_range.1),
                range_text(p.rho_lower, p.rho_upper)
            ));
        }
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

    /// `holds`, `FAILS`, or the proof's verdict for a condition on ρ.
    pub fn status(&self) -> String {
        match &self.proof {
            Some(p) if !p.decided => {
                format!("UNDECIDED (ρ in {})", range_text(p.rho_lower, p.rho_upper))
            }
            Some(_) if self.holds => "holds (proven)".into(),
            Some(_) => "FAILS (proven)".into(),
            None if self.holds => "holds".into(),
            None => "FAILS".into(),
        }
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
        proof: None,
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
        proof: None,
    });
    let (numer, case) = if disturbed {
        (2.0, "σ = 1")
    } else {
        (1.0, "σ = 0")
    };
    out.push(condition_3a(s, numer, case));
    out.push(Condition {
        id: "3b".into(),
        statement: "k2 > 0".into(),
        lhs: p.k2,
        relation: ">".into(),
        rhs: 0.0,
        holds: p.k2 > 0.0,
        note: None,
        proof: None,
    });
    let simple = |id: &str, statement: &str, lhs: f64, rhs: f64| Condition {
        id: id.into(),
        statement: statement.into(),
        lhs,
        relation: ">".into(),
        rhs,
        holds: lhs > rhs,
        note: None,
        proof: None,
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

/// Condition 3a, k1 > (numer + ρ²)/λmin(CCᵀ): its right-hand side from the estimate of ρ (as
/// printed since the first version), its verdict from ρ's proven bounds.
fn condition_3a(s: &Scenario, numer: f64, case: &str) -> Condition {
    let sp = &s.spectra;
    let k1 = s.protocol.k1;
    let rho = &sp.rho;
    let bound = |r: f64| (numer + r * r) / sp.cct_min;
    let rhs_lo = bound(rho.lower);
    let rhs_hi = rho.upper.map(bound);
    let (holds, verdict) = if rhs_hi.is_some_and(|b| k1 > b) {
        (true, "holds (proven)".to_string())
    } else if k1 <= rhs_lo {
        (false, "fails (proven)".to_string())
    } else {
        (
            false,
            format!("undecided (ρ in {})", range_text(rho.lower, rho.upper)),
        )
    };
    let decided = !verdict.starts_with("undecided");
    let note = format!(
        "ρ = {} ({}{}), proven in {} ({}); {case}. Needs ρ ≤ {:.4} for k1 = {k1} to meet it",
        rho.value,
        if rho.exact { "exact" } else { &rho.method },
        sp.rho_agent
            .map(|i| format!(", the largest ρ_i, of agent {i}'s own f"))
            .unwrap_or_default(),
        range_text(rho.lower, rho.upper),
        rho.bound_method,
        (k1 * sp.cct_min - numer).max(0.0).sqrt(),
    );
    Condition {
        id: "3a".into(),
        statement: format!("k1 > ({numer} + ρ²) / λmin(CCᵀ)"),
        lhs: k1,
        relation: ">".into(),
        rhs: bound(rho.value),
        holds,
        note: Some(note),
        proof: Some(Proof {
            verdict,
            decided,
            rho_lower: rho.lower,
            rho_upper: rho.upper,
            rhs_range: (rhs_lo, rhs_hi),
        }),
    }
}
