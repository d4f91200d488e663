//! Validation of the agents' model: `[dynamics]` (f and C) and `[exosystem]` (Q and K), with
//! their dimensions n, m and l.

use super::checks::{agent_entry, matrix};
use super::error::{ScenarioErrorKind, invalid};
use super::file::{DynamicsSection, ExosystemSection};
use super::limits::MAX_DIMENSION;
use crate::expr::Dynamics;
use nalgebra::DMatrix;

/// f compiled and the m×n output matrix C.
pub(super) fn validate_dynamics(
    d: &DynamicsSection,
) -> Result<(Dynamics, DMatrix<f64>), ScenarioErrorKind> {
    let fx = &d.f;
    if fx.is_empty() {
        return Err(invalid(
            "dynamics.f",
            "no components: give one expression per state component",
        ));
    }
    let n = fx.len();
    if n > MAX_DIMENSION {
        return Err(invalid(
            "dynamics.f",
            format!("{n} components: the state dimension n is limited to {MAX_DIMENSION}"),
        ));
    }
    let dynamics = Dynamics::compile(fx)?;
    let c = matrix(
        "dynamics.C",
        &d.c,
        None,
        Some((n, "n, the number of expressions in dynamics.f")),
    )?;
    if c.nrows() > MAX_DIMENSION {
        return Err(invalid(
            "dynamics.C",
            format!(
                "has {} rows: the output dimension m is limited to {MAX_DIMENSION}",
                c.nrows()
            ),
        ));
    }
    Ok((dynamics, c))
}

/// The l×l exosystem matrix Q and the n×l disturbance matrix K.
pub(super) fn validate_exosystem(
    e: &ExosystemSection,
    n: usize,
) -> Result<(DMatrix<f64>, DMatrix<f64>), ScenarioErrorKind> {
    let q = matrix("exosystem.Q", &e.q, None, None)?;
    let l = q.nrows();
    if l > MAX_DIMENSION {
        return Err(invalid(
            "exosystem.Q",
            format!("has {l} rows: the exosystem dimension l is limited to {MAX_DIMENSION}"),
        ));
    }
    if q.ncols() != l {
        return Err(invalid(
            "exosystem.Q",
            format!("is {l}×{} but must be square", q.ncols()),
        ));
    }
    let k = matrix(
        "exosystem.K",
        &e.k,
        Some((n, "n, the number of expressions in dynamics.f")),
        Some((l, "l, the size of exosystem.Q")),
    )?;
    Ok((q, k))
}

/// The agents' own f (`dynamics.agents`, docs/model.md §11.2), compiled: `None` for an agent
/// that uses `dynamics.f`.
pub(super) fn validate_agent_dynamics(
    d: &DynamicsSection,
    n_agents: usize,
) -> Result<Vec<Option<Dynamics>>, ScenarioErrorKind> {
    let n = d.f.len();
    let mut out: Vec<Option<Dynamics>> = vec![None; n_agents];
    let mut seen: Vec<Option<usize>> = vec![None; n_agents];
    for (k, entry) in d.agents.iter().enumerate() {
        let i = agent_entry("dynamics.agents", k, entry.id, &mut seen, "one f per agent")?;
        let field = format!("dynamics.agents[{k}]");
        if entry.f.len() != n {
            return Err(invalid(
                format!("{field}.f"),
                format!(
                    "agent {}: {} expressions, but dynamics.f has {n} (one per state component)",
                    i + 1,
                    entry.f.len()
                ),
            ));
        }
        let f = Dynamics::compile(&entry.f)
            .map_err(|e| invalid(format!("{field}.f"), format!("agent {}: {e}", i + 1)))?;
        out[i] = Some(f);
    }
    Ok(out)
}
