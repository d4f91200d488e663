//! Initial values: the seeded draw of `[initial]`, the explicit values of `initial.agents`, and
//! the resolved scenario that writes every value out.

use super::checks::{agent_index, check_finite, vector};
use super::error::{ScenarioErrorKind, invalid};
use super::file::{DisturbanceAgent, InitialAgent, InitialSection, ScenarioFile};
use super::model::AgentSetup;
use crate::rng::SplitMix64;

/// Dimensions the initial values must have.
#[derive(Debug, Clone, Copy)]
pub(super) struct Dims {
    pub n_agents: usize,
    /// State dimension.
    pub n: usize,
    /// Exosystem dimension.
    pub l: usize,
}

/// Every agent's initial values, with `onset` as its disturbance for now; and for each agent the
/// `initial.agents[k]` field that gave its d0 explicitly, if one did.
pub(super) fn initial_values(
    init: &InitialSection,
    dims: Dims,
    onset: Option<f64>,
) -> Result<(Vec<AgentSetup>, Vec<Option<String>>), ScenarioErrorKind> {
    for (name, r) in [
        ("initial.x_range", init.x_range),
        ("initial.d_range", init.d_range),
    ] {
        check_finite(&format!("{name}[0]"), r[0])?;
        check_finite(&format!("{name}[1]"), r[1])?;
        if r[0] > r[1] {
            return Err(invalid(
                name,
                format!("[{}, {}] has its bounds reversed", r[0], r[1]),
            ));
        }
    }
    let mut agents = draw(init, dims, onset);
    let given_d0 = apply_explicit(init, dims, &mut agents)?;
    Ok((agents, given_d0))
}

/// Every agent draws x0 then d0 in agent order, so the draw of one agent does not depend on which
/// others are given explicitly.
fn draw(init: &InitialSection, dims: Dims, onset: Option<f64>) -> Vec<AgentSetup> {
    let mut rng = SplitMix64::new(init.seed);
    (0..dims.n_agents)
        .map(|_| {
            let x0 = (0..dims.n)
                .map(|_| rng.uniform(init.x_range[0], init.x_range[1]))
                .collect();
            let d0 = (0..dims.l)
                .map(|_| rng.uniform(init.d_range[0], init.d_range[1]))
                .collect();
            AgentSetup {
                x0,
                xhat0: vec![0.0; dims.n],
                d0,
                dhat0: vec![0.0; dims.l],
                onset,
            }
        })
        .collect()
}

/// Overrides the drawn values with those of `initial.agents`.
fn apply_explicit(
    init: &InitialSection,
    dims: Dims,
    agents: &mut [AgentSetup],
) -> Result<Vec<Option<String>>, ScenarioErrorKind> {
    let (n, l) = (dims.n, dims.l);
    let mut given_d0 = vec![None; dims.n_agents];
    let mut seen = vec![None; dims.n_agents];
    for (k, a) in init.agents.iter().enumerate() {
        let field = format!("initial.agents[{k}]");
        let i = agent_index(&format!("{field}.id"), a.id, dims.n_agents)?;
        if let Some(first) = seen[i].replace(k) {
            return Err(invalid(
                format!("{field}.id"),
                format!(
                    "agent {} already has initial values in initial.agents[{first}]",
                    a.id
                ),
            ));
        }
        let setup = &mut agents[i];
        if let Some(v) = &a.x0 {
            setup.x0 = vector(&format!("{field}.x0"), v, n, "the state x")?;
        }
        if let Some(v) = &a.xhat0 {
            setup.xhat0 = vector(&format!("{field}.xhat0"), v, n, "the state x")?;
        }
        if let Some(v) = &a.d0 {
            setup.d0 = vector(&format!("{field}.d0"), v, l, "the exosystem state d")?;
            given_d0[i] = Some(field.clone());
        }
        if let Some(v) = &a.dhat0 {
            setup.dhat0 = vector(&format!("{field}.dhat0"), v, l, "the exosystem state d")?;
        }
    }
    Ok(given_d0)
}

/// The scenario with every agent's initial values and disturbance written out.
pub(super) fn resolve(file: &ScenarioFile, agents: &[AgentSetup]) -> ScenarioFile {
    let mut out = file.clone();
    out.initial.agents = agents
        .iter()
        .enumerate()
        .map(|(i, a)| InitialAgent {
            id: i + 1,
            x0: Some(a.x0.clone()),
            d0: Some(a.d0.clone()),
            xhat0: Some(a.xhat0.clone()),
            dhat0: Some(a.dhat0.clone()),
        })
        .collect();
    out.disturbance.agents = agents
        .iter()
        .enumerate()
        .map(|(i, a)| DisturbanceAgent {
            id: i + 1,
            sigma: Some(a.onset.is_some()),
            onset: a.onset,
            d0: None,
        })
        .collect();
    if let Some(links) = &mut out.links {
        links.seed.get_or_insert(file.initial.seed);
    }
    out
}
