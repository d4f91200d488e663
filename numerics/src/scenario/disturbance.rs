//! Validation of `[disturbance]`: which agents are disturbed (σ_i), from when on, and with which
//! exosystem state.

use super::checks::{agent_index, check_finite, vector};
use super::error::{ScenarioErrorKind, invalid};
use super::file::DisturbanceSection;
use super::model::{AgentSetup, Protocol, Solver, pre_t_gap};
use super::solver::skipped_message;

/// Applies `disturbance.agents` to the agents; `given_d0[i]` names the `initial.agents` entry
/// that already gave agent i's d0, and `l` is the exosystem dimension.
pub(super) fn apply_disturbances(
    d: &DisturbanceSection,
    agents: &mut [AgentSetup],
    given_d0: &[Option<String>],
    l: usize,
    protocol: &Protocol,
    solver: &Solver,
) -> Result<(), ScenarioErrorKind> {
    let n_agents = agents.len();
    let mut seen = vec![None; n_agents];
    for (k, a) in d.agents.iter().enumerate() {
        let field = format!("disturbance.agents[{k}]");
        let i = agent_index(&format!("{field}.id"), a.id, n_agents)?;
        if let Some(first) = seen[i].replace(k) {
            return Err(invalid(
                format!("{field}.id"),
                format!(
                    "agent {} is already configured in disturbance.agents[{first}]",
                    a.id
                ),
            ));
        }
        let sigma = a.sigma.unwrap_or(true);
        if !sigma && (a.onset.is_some() || a.d0.is_some()) {
            return Err(invalid(
                field,
                format!(
                    "agent {}: sigma = false, so onset and d0 have no meaning",
                    a.id
                ),
            ));
        }
        let setup = &mut agents[i];
        setup.onset = if sigma {
            let onset = a.onset.unwrap_or(protocol.t0);
            check_onset(&format!("{field}.onset"), onset, protocol, solver)?;
            Some(onset)
        } else {
            None
        };
        if let Some(v) = &a.d0 {
            if let Some(other) = &given_d0[i] {
                return Err(invalid(
                    format!("{field}.d0"),
                    format!(
                        "agent {}: d0 is also given in {other}.d0; give it once",
                        a.id
                    ),
                ));
            }
            setup.d0 = vector(&format!("{field}.d0"), v, l, "the exosystem state d")?;
        }
    }
    Ok(())
}

/// An onset inside the run [t0, t_end) and outside the last ε before T, which the clock skips.
fn check_onset(
    field: &str,
    onset: f64,
    protocol: &Protocol,
    solver: &Solver,
) -> Result<(), ScenarioErrorKind> {
    check_finite(field, onset)?;
    if onset < protocol.t0 || onset >= solver.t_end {
        return Err(invalid(
            field,
            format!(
                "{onset} is outside the run [t0, t_end) = [{}, {})",
                protocol.t0, solver.t_end
            ),
        ));
    }
    let eps = pre_t_gap(protocol, solver);
    if let Some(gap) = protocol.skipped_gap(onset, eps) {
        return Err(invalid(field, skipped_message(onset, eps, gap.1, protocol)));
    }
    Ok(())
}
