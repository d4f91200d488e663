//! The signed communication graph: undirected weighted edges, the bipartition into V1/V2
//! (s_i = ±1), structural balance, and the Laplacian spectrum the gains are derived from.
//!
//! Agents are 0-based inside the crate and 1-based in every message a user reads.

use nalgebra::{DMatrix, SymmetricEigen};
use std::collections::VecDeque;
use thiserror::Error;

/// An undirected edge between agents i and j (0-based).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Edge {
    /// One end.
    pub i: usize,
    /// The other end.
    pub j: usize,
    /// a_ij > 0.
    pub weight: f64,
}

/// What can be wrong with a graph description.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum GraphError {
    /// λ2(L) = 0.
    #[error(
        "network.edges: the graph is not connected (Assumption 2 needs λ2(L) > 0); its components are {}",
        format_components(.components)
    )]
    Disconnected {
        /// The connected components, 0-based agents.
        components: Vec<Vec<usize>>,
    },
    /// No bipartition agrees with the edge signs.
    #[error(
        "network.edges: the signed graph is not structurally balanced, so no grouping exists; \
         the cycle {} has an odd number ({negative}) of negative edges. Fix a sign or give network.groups",
        format_cycle(.cycle)
    )]
    Unbalanced {
        /// A cycle with an odd number of negative edges, 0-based agents.
        cycle: Vec<usize>,
        /// Its negative edges.
        negative: usize,
    },
    /// An edge's sign contradicts the given groups.
    #[error(
        "network.edges[{edge}] ({}–{}) has sign {sign:+}, but network.groups puts agent {} in V{} and agent {} in V{}, which needs sign {expected:+}",
        .i + 1, .j + 1, .i + 1, group_number(*.s_i), .j + 1, group_number(*.s_j)
    )]
    SignDisagrees {
        /// Index into `network.edges`.
        edge: usize,
        /// One end, 0-based.
        i: usize,
        /// The other end, 0-based.
        j: usize,
        /// The sign given.
        sign: i8,
        /// The sign s_i·s_j the groups imply.
        expected: i8,
        /// s_i.
        s_i: i8,
        /// s_j.
        s_j: i8,
    },
}

fn group_number(s: i8) -> u8 {
    if s > 0 { 1 } else { 2 }
}

/// At most this many components, and this many agents of each, are listed in a message.
const LISTED: usize = 8;

fn format_components(components: &[Vec<usize>]) -> String {
    let mut parts: Vec<String> = components
        .iter()
        .take(LISTED)
        .map(|c| {
            let mut ids: Vec<String> = c.iter().take(LISTED).map(|a| (a + 1).to_string()).collect();
            if c.len() > LISTED {
                ids.push(format!("… ({} agents)", c.len()));
            }
            format!("{{{}}}", ids.join(", "))
        })
        .collect();
    if components.len() > LISTED {
        parts.push(format!(
            "{} more ({} components in all)",
            components.len() - LISTED,
            components.len()
        ));
    }
    parts.join(" and ")
}

fn format_cycle(cycle: &[usize]) -> String {
    let mut ids: Vec<String> = cycle.iter().map(|a| (a + 1).to_string()).collect();
    if let Some(first) = cycle.first() {
        ids.push((first + 1).to_string());
    }
    ids.join("–")
}

/// An adjacency list entry as one agent sees it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Neighbour {
    /// The neighbour, 0-based.
    pub agent: usize,
    /// a_ij.
    pub weight: f64,
    /// s_ij = s_i·s_j: +1 cooperative, −1 antagonistic.
    pub sign: f64,
}

/// A validated, connected, structurally balanced signed graph.
#[derive(Debug, Clone)]
pub struct SignedGraph {
    n: usize,
    edges: Vec<Edge>,
    signs: Vec<i8>,
    neighbours: Vec<Vec<Neighbour>>,
}

impl SignedGraph {
    /// Builds the graph from undirected edges (already checked for range, self-loops, duplicates
    /// and weights) and either explicit groups or per-edge signs (or both, which must agree).
    pub fn new(
        n: usize,
        edges: Vec<Edge>,
        edge_signs: Option<&[i8]>,
        groups: Option<&[i8]>,
    ) -> Result<Self, GraphError> {
        let adjacency = adjacency(n, &edges);
        let components = components(n, &adjacency);
        if components.len() > 1 {
            return Err(GraphError::Disconnected { components });
        }
        let signs = match (groups, edge_signs) {
            (Some(g), Some(es)) => {
                for (k, (e, &s)) in edges.iter().zip(es).enumerate() {
                    let expected = g[e.i] * g[e.j];
                    if s != expected {
                        return Err(GraphError::SignDisagrees {
                            edge: k,
                            i: e.i,
                            j: e.j,
                            sign: s,
                            expected,
                            s_i: g[e.i],
                            s_j: g[e.j],
                        });
                    }
                }
                g.to_vec()
            }
            (Some(g), None) => g.to_vec(),
            (None, Some(es)) => two_colouring(n, &edges, es)?,
            // No groups and no signs: every edge cooperative, one group.
            (None, None) => vec![1; n],
        };
        let neighbours = (0..n)
            .map(|i| {
                let mut list: Vec<Neighbour> = edges
                    .iter()
                    .filter_map(|e| {
                        let other = if e.i == i {
                            e.j
                        } else if e.j == i {
                            e.i
                        } else {
                            return None;
                        };
                        Some(Neighbour {
                            agent: other,
                            weight: e.weight,
                            sign: f64::from(signs[i] * signs[other]),
                        })
                    })
                    .collect();
                // A fixed order makes the consensus sum, and so every bit of the run, independent
                // of how the edges were listed.
                list.sort_by_key(|nb| nb.agent);
                list
            })
            .collect();
        Ok(Self {
            n,
            edges,
            signs,
            neighbours,
        })
    }

    /// N, the number of agents.
    pub fn len(&self) -> usize {
        self.n
    }

    /// Whether the graph has no agents (never, once validated).
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// The edges, in the order given.
    pub fn edges(&self) -> &[Edge] {
        &self.edges
    }

    /// s_i for every agent: +1 in V1, −1 in V2.
    pub fn signs(&self) -> &[i8] {
        &self.signs
    }

    /// Agent i's neighbours, in the order the edges give them.
    pub fn neighbours(&self, i: usize) -> &[Neighbour] {
        &self.neighbours[i]
    }

    /// The largest number of neighbours of any agent.
    pub fn max_degree(&self) -> usize {
        self.neighbours.iter().map(Vec::len).max().unwrap_or(0)
    }

    /// L = D − A on the unsigned weights.
    pub fn laplacian(&self) -> DMatrix<f64> {
        let mut l = DMatrix::zeros(self.n, self.n);
        for e in &self.edges {
            l[(e.i, e.j)] -= e.weight;
            l[(e.j, e.i)] -= e.weight;
            l[(e.i, e.i)] += e.weight;
            l[(e.j, e.j)] += e.weight;
        }
        l
    }

    /// λ2 of the Laplacian of the edges with `active[e]` (edge order), 0 when that graph is
    /// disconnected (round-off below 1e-12 counts as 0): a topology epoch's (docs/model.md §11.1).
    pub fn lambda2_of(&self, active: &[bool]) -> f64 {
        let edges: Vec<Edge> = self
            .edges
            .iter()
            .zip(active)
            .filter(|(_, on)| **on)
            .map(|(e, _)| *e)
            .collect();
        let sub = Self {
            edges,
            ..self.clone()
        };
        let (lambda2, _) = sub.laplacian_spectrum();
        if lambda2 <= 1e-12 { 0.0 } else { lambda2 }
    }

    /// (λ2, λmax) of the Laplacian.
    pub fn laplacian_spectrum(&self) -> (f64, f64) {
        let mut ev: Vec<f64> = SymmetricEigen::new(self.laplacian())
            .eigenvalues
            .iter()
            .copied()
            .collect();
        ev.sort_by(f64::total_cmp);
        let lambda2 = ev.get(1).copied().unwrap_or(0.0);
        let lambda_max = ev.last().copied().unwrap_or(0.0);
        (lambda2, lambda_max)
    }
}

fn adjacency(n: usize, edges: &[Edge]) -> Vec<Vec<(usize, usize)>> {
    let mut adj = vec![Vec::new(); n];
    for (k, e) in edges.iter().enumerate() {
        adj[e.i].push((e.j, k));
        adj[e.j].push((e.i, k));
    }
    adj
}

fn components(n: usize, adj: &[Vec<(usize, usize)>]) -> Vec<Vec<usize>> {
    let mut seen = vec![false; n];
    let mut out = Vec::new();
    for start in 0..n {
        if seen[start] {
            continue;
        }
        let mut comp = vec![start];
        seen[start] = true;
        let mut queue = VecDeque::from([start]);
        while let Some(v) = queue.pop_front() {
            for &(w, _) in &adj[v] {
                if !seen[w] {
                    seen[w] = true;
                    comp.push(w);
                    queue.push_back(w);
                }
            }
        }
        comp.sort_unstable();
        out.push(comp);
    }
    out
}

/// Groups from signed edges: BFS from agent 1 (which lands in V1). A conflicting edge closes a
/// cycle through the BFS tree with an odd number of negative edges, which is reported.
fn two_colouring(n: usize, edges: &[Edge], edge_signs: &[i8]) -> Result<Vec<i8>, GraphError> {
    let adj = adjacency(n, edges);
    let mut colour: Vec<i8> = vec![0; n];
    let mut parent: Vec<Option<usize>> = vec![None; n];
    let mut depth = vec![0usize; n];
    for start in 0..n {
        if colour[start] != 0 {
            continue;
        }
        colour[start] = 1;
        let mut queue = VecDeque::from([start]);
        while let Some(v) = queue.pop_front() {
            for &(w, k) in &adj[v] {
                let wanted = colour[v] * edge_signs[k];
                if colour[w] == 0 {
                    colour[w] = wanted;
                    parent[w] = Some(v);
                    depth[w] = depth[v] + 1;
                    queue.push_back(w);
                } else if colour[w] != wanted {
                    let cycle = tree_cycle(v, w, &parent, &depth);
                    let negative = cycle_negative_edges(&cycle, edges, edge_signs);
                    return Err(GraphError::Unbalanced { cycle, negative });
                }
            }
        }
    }
    Ok(colour)
}

fn tree_cycle(v: usize, w: usize, parent: &[Option<usize>], depth: &[usize]) -> Vec<usize> {
    let (mut a, mut b) = (v, w);
    let mut left = vec![a];
    let mut right = vec![b];
    while depth[a] > depth[b] {
        a = parent[a].unwrap_or(a);
        left.push(a);
    }
    while depth[b] > depth[a] {
        b = parent[b].unwrap_or(b);
        right.push(b);
    }
    while a != b {
        a = parent[a].unwrap_or(a);
        b = parent[b].unwrap_or(b);
        left.push(a);
        right.push(b);
    }
    right.pop();
    right.reverse();
    left.extend(right);
    left
}

fn cycle_negative_edges(cycle: &[usize], edges: &[Edge], signs: &[i8]) -> usize {
    let mut count = 0;
    for k in 0..cycle.len() {
        let (a, b) = (cycle[k], cycle[(k + 1) % cycle.len()]);
        if let Some(idx) = edges
            .iter()
            .position(|e| (e.i == a && e.j == b) || (e.i == b && e.j == a))
            && signs[idx] < 0
        {
            count += 1;
        }
    }
    count
}

#[cfg(test)]
mod tests {
    use super::*;

    fn e(i: usize, j: usize) -> Edge {
        Edge {
            i: i - 1,
            j: j - 1,
            weight: 1.0,
        }
    }

    pub(crate) fn paper_edges() -> Vec<Edge> {
        vec![
            e(1, 2),
            e(2, 3),
            e(3, 4),
            e(4, 1),
            e(2, 4),
            e(5, 6),
            e(6, 7),
            e(7, 8),
            e(8, 9),
            e(9, 10),
            e(10, 5),
            e(6, 9),
            e(1, 5),
            e(3, 8),
        ]
    }

    #[test]
    fn paper_spectrum() {
        let mut groups = vec![1i8; 4];
        groups.extend([-1i8; 6]);
        let g = SignedGraph::new(10, paper_edges(), None, Some(&groups)).unwrap();
        let (l2, lmax) = g.laplacian_spectrum();
        assert!((l2 - 0.5858).abs() < 5e-5, "{l2}");
        assert!((lmax - 5.3429).abs() < 5e-5, "{lmax}");
        let n1 = g.neighbours(0);
        assert_eq!(
            n1.iter().map(|n| n.agent).collect::<Vec<_>>(),
            vec![1, 3, 4]
        );
        assert_eq!(n1[2].sign, -1.0);
    }

    #[test]
    fn groups_from_signs() {
        let edges = paper_edges();
        let signs: Vec<i8> = edges
            .iter()
            .map(|e| if (e.i < 4) == (e.j < 4) { 1 } else { -1 })
            .collect();
        let g = SignedGraph::new(10, edges, Some(&signs), None).unwrap();
        assert_eq!(g.signs(), &[1, 1, 1, 1, -1, -1, -1, -1, -1, -1]);
    }

    #[test]
    fn unbalanced_names_an_odd_cycle() {
        let edges = vec![e(1, 2), e(2, 3), e(3, 1), e(3, 4)];
        let signs = [1, 1, -1, -1];
        let err = SignedGraph::new(4, edges.clone(), Some(&signs), None).unwrap_err();
        let GraphError::Unbalanced { cycle, negative } = &err else {
            panic!("{err}")
        };
        assert_eq!(negative % 2, 1);
        let mut sorted = cycle.clone();
        sorted.sort_unstable();
        assert_eq!(sorted, vec![0, 1, 2]);
        assert!(err.to_string().contains("odd number"));
    }

    #[test]
    fn disconnected_names_components() {
        let err = SignedGraph::new(4, vec![e(1, 2), e(3, 4)], None, None).unwrap_err();
        assert_eq!(
            err.to_string(),
            "network.edges: the graph is not connected (Assumption 2 needs λ2(L) > 0); its components are {1, 2} and {3, 4}"
        );
    }

    #[test]
    fn disagreeing_signs_name_the_edge() {
        let err = SignedGraph::new(2, vec![e(1, 2)], Some(&[1]), Some(&[1, -1])).unwrap_err();
        assert!(err.to_string().contains("network.edges[0] (1–2)"), "{err}");
    }
}
