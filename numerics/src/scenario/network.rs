//! Validation of `[network]`: agent count, edges and groups, into the signed graph.

use super::checks::{agent_index, check_finite};
use super::error::{ScenarioErrorKind, invalid};
use super::file::NetworkSection;
use super::limits::MAX_AGENTS;
use crate::graph::{Edge, SignedGraph};

/// The signed graph of `[network]`.
pub(super) fn validate_network(net: &NetworkSection) -> Result<SignedGraph, ScenarioErrorKind> {
    let n_agents = net.agents;
    if n_agents < 2 {
        return Err(invalid(
            "network.agents",
            format!("{n_agents} agents: consensus needs at least 2"),
        ));
    }
    if n_agents > MAX_AGENTS {
        return Err(invalid(
            "network.agents",
            format!(
                "{n_agents} agents is beyond what ptbc supports ({MAX_AGENTS}): validation \
                 computes dense spectra of the N×N Laplacian (O(N³) time, O(N²) memory)"
            ),
        ));
    }
    let edges = edges(net)?;
    let groups = groups(net)?;
    let signs_given = if edges.any_sign || groups.is_none() {
        Some(edges.signs.as_slice())
    } else {
        None
    };
    Ok(SignedGraph::new(
        n_agents,
        edges.edges,
        signs_given,
        groups.as_deref(),
    )?)
}

/// The edges of `network.edges` with their signs (+1 where none is given).
struct Edges {
    edges: Vec<Edge>,
    signs: Vec<i8>,
    /// Whether any edge gives its sign.
    any_sign: bool,
}

fn edges(net: &NetworkSection) -> Result<Edges, ScenarioErrorKind> {
    let n_agents = net.agents;
    if net.edges.is_empty() {
        return Err(invalid(
            "network.edges",
            "no edges: the graph must be connected",
        ));
    }
    let mut out = Edges {
        edges: Vec::with_capacity(net.edges.len()),
        signs: Vec::with_capacity(net.edges.len()),
        any_sign: false,
    };
    let mut seen = std::collections::HashMap::new();
    for (k, spec) in net.edges.iter().enumerate() {
        let field = format!("network.edges[{k}]");
        let i = agent_index(&format!("{field}.between"), spec.between[0], n_agents)?;
        let j = agent_index(&format!("{field}.between"), spec.between[1], n_agents)?;
        if i == j {
            return Err(invalid(
                format!("{field}.between"),
                format!(
                    "self-loop at agent {}: an edge joins two different agents",
                    i + 1
                ),
            ));
        }
        let key = (i.min(j), i.max(j));
        if let Some(first) = seen.insert(key, k) {
            return Err(invalid(
                field,
                format!(
                    "duplicate edge {}–{}: already given as network.edges[{first}]",
                    key.0 + 1,
                    key.1 + 1
                ),
            ));
        }
        check_finite(&format!("{field}.weight"), spec.weight)?;
        if spec.weight <= 0.0 {
            return Err(invalid(
                format!("{field}.weight"),
                format!("{} ≤ 0: weights a_ij must be positive", spec.weight),
            ));
        }
        match spec.sign {
            None => out.signs.push(1),
            Some(s @ (1 | -1)) => {
                out.any_sign = true;
                out.signs.push(s as i8);
            }
            Some(s) => {
                return Err(invalid(
                    format!("{field}.sign"),
                    format!("{s}: a sign is +1 (cooperative) or -1 (antagonistic)"),
                ));
            }
        }
        out.edges.push(Edge {
            i,
            j,
            weight: spec.weight,
        });
    }
    Ok(out)
}

/// s_i of every agent from `network.groups` (+1 in V1, -1 in V2), if given.
fn groups(net: &NetworkSection) -> Result<Option<Vec<i8>>, ScenarioErrorKind> {
    let n_agents = net.agents;
    let Some(lists) = &net.groups else {
        return Ok(None);
    };
    if lists.len() != 2 {
        return Err(invalid(
            "network.groups",
            format!("has {} lists; give exactly two: [V1, V2]", lists.len()),
        ));
    }
    let mut s = vec![0i8; n_agents];
    for (g, list) in lists.iter().enumerate() {
        for &id in list {
            let i = agent_index(&format!("network.groups[{g}]"), id, n_agents)?;
            if s[i] != 0 {
                return Err(invalid(
                    format!("network.groups[{g}]"),
                    format!("agent {id} is listed twice"),
                ));
            }
            s[i] = if g == 0 { 1 } else { -1 };
        }
    }
    if let Some(missing) = s.iter().position(|&x| x == 0) {
        return Err(invalid(
            "network.groups",
            format!("agent {} is in neither group", missing + 1),
        ));
    }
    Ok(Some(s))
}
