//! Validation of a whole scenario file, section by section in a fixed order (so the first
//! problem reported does not depend on anything else), into a [`Scenario`].

use super::checks::check_name;
use super::disturbance::apply_disturbances;
use super::error::{ScenarioErrorKind, invalid};
use super::file::ScenarioFile;
use super::initial::{Dims, initial_values, resolve};
use super::links::validate_links;
use super::model::{AgentSetup, Scenario};
use super::network::validate_network;
use super::plant::{validate_agent_dynamics, validate_dynamics, validate_exosystem};
use super::protocol::validate_protocol;
use super::solver::validate_solver;
use crate::expr::Dynamics;
use crate::graph::SignedGraph;
use crate::spectra::Spectra;
use nalgebra::DMatrix;

/// The scenario of `file`, or the first thing wrong with it. `known`: the spectra of this very
/// file (or of one with the same network, dynamics and exosystem), computed by an earlier
/// validation (their ρ estimation is the costly part); used when their box is this file's.
pub(super) fn validate(
    file: ScenarioFile,
    known: Option<Spectra>,
) -> Result<Scenario, ScenarioErrorKind> {
    check_name(&file.name)?;
    let graph = validate_network(&file.network)?;
    let (dynamics, c) = validate_dynamics(&file.dynamics)?;
    let agent_dynamics = validate_agent_dynamics(&file.dynamics, file.network.agents)?;
    let (q, k) = validate_exosystem(&file.exosystem, c.ncols())?;
    let protocol = validate_protocol(&file.protocol, file.solver.tau_max)?;
    let solver = validate_solver(&file.solver, &protocol)?;
    let links = validate_links(
        file.links.as_ref(),
        &file.network,
        file.initial.seed,
        &protocol,
        &solver,
    )?;
    if protocol.repeats() && !links.is_continuous() {
        // The link model moves instants out of the one skipped interval before T only
        // (docs/model.md §10.3); repeated windows would need it before every window end.
        return Err(invalid(
            "protocol.after_T",
            "\"repeat\" cannot be combined with sampled, delayed, lossy or switching links \
             ([links], docs/model.md §10): the link model knows only the one interval before T \
             that the clock skips; use after_T = \"hold_k1\" or continuous links",
        ));
    }
    let dims = Dims {
        n_agents: file.network.agents,
        n: c.ncols(),
        l: q.nrows(),
    };
    let onset = file.disturbance.enabled.then_some(protocol.t0);
    let (mut agents, given_d0) = initial_values(&file.initial, dims, onset)?;
    apply_disturbances(
        &file.disturbance,
        &mut agents,
        &given_d0,
        dims.l,
        &protocol,
        &solver,
    )?;
    let spectra = spectra(
        (&graph, &dynamics, &agent_dynamics),
        (&c, &q, &k),
        file.initial.x_range,
        &agents,
        known,
    )?;
    let resolved = resolve(&file, &agents);
    Ok(Scenario {
        spectra,
        name: file.name,
        description: file.description,
        graph,
        dynamics,
        agent_dynamics,
        links,
        c,
        q,
        k,
        protocol,
        agents,
        solver,
        resolved,
    })
}

/// The spectra, refused when a disturbance acts but K lacks the rank g0 needs.
///
/// ρ is estimated over initial.x_range widened to every agent's x0 and x̂0; the range is used
/// even when every value is explicit, so a resolved scenario has the same ρ, hence the same
/// clock, as the seeded one it came from. With agents of their own f, ρ = max ρ_i over the same
/// box (docs/model.md §11.2).
fn spectra(
    (graph, dynamics, agent_dynamics): (&SignedGraph, &Dynamics, &[Option<Dynamics>]),
    (c, q, k): (&DMatrix<f64>, &DMatrix<f64>, &DMatrix<f64>),
    x_range: [f64; 2],
    agents: &[AgentSetup],
    known: Option<Spectra>,
) -> Result<Spectra, ScenarioErrorKind> {
    let n = c.ncols();
    let mut box_lo = vec![x_range[0]; n];
    let mut box_hi = vec![x_range[1]; n];
    for a in agents {
        for v in [&a.x0, &a.xhat0] {
            for (d, &x) in v.iter().enumerate() {
                box_lo[d] = box_lo[d].min(x);
                box_hi[d] = box_hi[d].max(x);
            }
        }
    }
    // Known spectra of another box (a variant with a wider x_range) would carry the wrong ρ.
    let spectra = match known {
        Some(s) if s.rho.box_lo == box_lo && s.rho.box_hi == box_hi => s,
        _ => {
            let mut s = Spectra::new(graph, dynamics, c, q, k, &box_lo, &box_hi)?;
            for (i, f) in agent_dynamics.iter().enumerate() {
                if let Some(f) = f {
                    s.raise_rho(f, i + 1, &box_lo, &box_hi)?;
                }
            }
            s
        }
    };
    if agents.iter().any(|a| a.onset.is_some()) && !spectra.g0.is_finite() {
        return Err(invalid(
            "exosystem.K",
            format!(
                "λmin(KKᵀ) = {:e}: K has rank below n, so the disturbance-observer gain g0 (docs/model.md §3) is undefined; \
                 disable the disturbance or give K full row rank",
                spectra.kkt_min
            ),
        ));
    }
    Ok(spectra)
}
