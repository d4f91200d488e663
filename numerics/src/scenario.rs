//! Scenario files: the TOML format (every key of docs/model.md §1–§7 and the solver), its validation
//! into a [`Scenario`] the rest of the system can trust, and the seeded initial-condition draw.
//!
//! Validation happens once, before anything runs; every error names the key and, where there is
//! one, the agent (1-based) or edge.

use crate::conditions::Spectra;
use crate::expr::{Dynamics, ExprError};
use crate::graph::{Edge, GraphError, SignedGraph};
use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};
use std::io::Read;
use std::path::Path;
use thiserror::Error;

/// The paper's Example 1, the default scenario.
pub const PAPER_EXAMPLE: &str = include_str!("../../scenarios/paper-example-1.toml");

/// Scenario files larger than this are refused before parsing.
pub const MAX_SCENARIO_BYTES: u64 = 16 * 1024 * 1024;

/// Largest network a scenario may describe. Validation computes dense eigenvalues of N×N
/// matrices (O(N³)): about 1 s at N = 1000 and 10 s at N = 2000 on two cores, so a larger N is
/// refused before any matrix is built. The process network has its own, usually lower, limits
/// (file descriptors, processes; see `ptbc run`).
pub const MAX_AGENTS: usize = 2000;

/// Gains, weights and matrix entries beyond this magnitude are refused: the step schedule they
/// imply would not finish, and products of them overflow.
pub const MAX_MAGNITUDE: f64 = 1e9;

/// State, output and exosystem dimensions (n, m, l) beyond this are refused: the conditions check
/// differentiates f symbolically (n² derivatives) and samples its Jacobian, and every spectrum is
/// dense, so a larger model would take minutes or exhaust memory before anything runs.
pub const MAX_DIMENSION: usize = 64;

/// solver.max_steps beyond this is refused: the whole step schedule is held in memory (about
/// 100 bytes a grid point), so a larger budget would exhaust it rather than fail cleanly.
pub const MAX_STEPS_LIMIT: u64 = 100_000_000;

/// Longest scenario name, in characters: the name is the default results directory.
pub const MAX_NAME_LEN: usize = 128;

#[derive(Debug, Error)]
pub enum ScenarioErrorKind {
    #[error("cannot read the file: {0}")]
    Io(#[from] std::io::Error),
    #[error("the file is {size} bytes; scenario files are limited to {MAX_SCENARIO_BYTES} bytes")]
    TooLarge { size: u64 },
    #[error("the file is not valid UTF-8 text (byte {offset}): a scenario is a TOML text file")]
    NotText { offset: usize },
    #[error("{0}")]
    Syntax(String),
    #[error("{field}: {message}")]
    Invalid { field: String, message: String },
    #[error(transparent)]
    Graph(#[from] GraphError),
    #[error(transparent)]
    Expr(#[from] ExprError),
}

/// A scenario that could not be loaded; `origin` is the file name or `<default>`.
#[derive(Debug, Error)]
#[error("scenario {origin}: {kind}")]
pub struct ScenarioError {
    pub origin: String,
    pub kind: ScenarioErrorKind,
}

impl ScenarioError {
    /// The key the problem is in, when it is one key.
    pub fn field(&self) -> Option<&str> {
        match &self.kind {
            ScenarioErrorKind::Invalid { field, .. } => Some(field),
            _ => None,
        }
    }
}

fn invalid(field: impl Into<String>, message: impl Into<String>) -> ScenarioErrorKind {
    ScenarioErrorKind::Invalid {
        field: field.into(),
        message: message.into(),
    }
}

// ---------------------------------------------------------------------------------------------
// File format
// ---------------------------------------------------------------------------------------------

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ScenarioFile {
    pub name: String,
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub description: String,
    pub network: NetworkSection,
    pub dynamics: DynamicsSection,
    pub exosystem: ExosystemSection,
    pub protocol: ProtocolSection,
    #[serde(default)]
    pub initial: InitialSection,
    #[serde(default)]
    pub disturbance: DisturbanceSection,
    #[serde(default)]
    pub solver: SolverSection,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct NetworkSection {
    pub agents: usize,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub groups: Option<Vec<Vec<usize>>>,
    pub edges: Vec<EdgeSpec>,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct EdgeSpec {
    #[serde(deserialize_with = "exactly_two")]
    pub between: [usize; 2],
    #[serde(default = "one")]
    pub weight: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sign: Option<i64>,
}

fn one() -> f64 {
    1.0
}

/// A pair from an array of exactly two entries: toml hands a fixed-size array the first two
/// entries of a longer one and drops the rest without a word (`between = [2, 3, 4]`).
fn exactly_two<'de, D, T>(d: D) -> Result<[T; 2], D::Error>
where
    D: serde::Deserializer<'de>,
    T: Deserialize<'de>,
{
    let v = Vec::<T>::deserialize(d)?;
    let len = v.len();
    <[T; 2]>::try_from(v).map_err(|_| serde::de::Error::invalid_length(len, &"exactly two entries"))
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct DynamicsSection {
    pub f: Vec<String>,
    #[serde(rename = "C")]
    pub c: Vec<Vec<f64>>,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ExosystemSection {
    #[serde(rename = "Q")]
    pub q: Vec<Vec<f64>>,
    #[serde(rename = "K")]
    pub k: Vec<Vec<f64>>,
}

#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum ProtocolKind {
    /// Theorem 1: c(t) = k1 + k2·μ̇/μ, singular at t0 + T.
    #[default]
    Prescribed,
    /// The paper's Fig. 3 baseline: c(t) ≡ 1 in u, in the observer and in g.
    Asymptotic,
}

impl ProtocolKind {
    pub fn as_str(self) -> &'static str {
        match self {
            ProtocolKind::Prescribed => "prescribed",
            ProtocolKind::Asymptotic => "asymptotic",
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ProtocolSection {
    #[serde(default)]
    pub kind: ProtocolKind,
    #[serde(rename = "T")]
    pub t_prescribed: f64,
    #[serde(default)]
    pub t0: f64,
    pub h: f64,
    pub k1: f64,
    pub k2: f64,
    pub alpha: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct InitialSection {
    #[serde(default = "default_seed")]
    pub seed: u64,
    #[serde(default = "default_range", deserialize_with = "exactly_two")]
    pub x_range: [f64; 2],
    #[serde(default = "default_range", deserialize_with = "exactly_two")]
    pub d_range: [f64; 2],
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub agents: Vec<InitialAgent>,
}

impl Default for InitialSection {
    fn default() -> Self {
        Self {
            seed: default_seed(),
            x_range: default_range(),
            d_range: default_range(),
            agents: Vec::new(),
        }
    }
}

fn default_seed() -> u64 {
    1
}

fn default_range() -> [f64; 2] {
    [-10.0, 10.0]
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Default)]
#[serde(deny_unknown_fields)]
pub struct InitialAgent {
    pub id: usize,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub x0: Option<Vec<f64>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub d0: Option<Vec<f64>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub xhat0: Option<Vec<f64>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dhat0: Option<Vec<f64>>,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct DisturbanceSection {
    /// σ_i for every agent not listed in `agents`.
    #[serde(default = "yes")]
    pub enabled: bool,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub agents: Vec<DisturbanceAgent>,
}

impl Default for DisturbanceSection {
    fn default() -> Self {
        Self {
            enabled: true,
            agents: Vec::new(),
        }
    }
}

fn yes() -> bool {
    true
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Default)]
#[serde(deny_unknown_fields)]
pub struct DisturbanceAgent {
    pub id: usize,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sigma: Option<bool>,
    /// σ_i switches from 0 to 1 here; default t0.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub onset: Option<f64>,
    /// Exosystem state d_i at the onset.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub d0: Option<Vec<f64>>,
}

#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum Scheme {
    /// Classical RK4; neighbour estimates exchanged at every stage (four exchanges per step).
    #[default]
    Rk4,
    /// Forward Euler, one exchange per step. First order.
    Euler,
}

impl Scheme {
    pub fn as_str(self) -> &'static str {
        match self {
            Scheme::Rk4 => "rk4",
            Scheme::Euler => "euler",
        }
    }

    /// Exchanges (stages) per step.
    pub fn stages(self) -> usize {
        match self {
            Scheme::Rk4 => 4,
            Scheme::Euler => 1,
        }
    }

    pub fn order(self) -> u32 {
        match self {
            Scheme::Rk4 => 4,
            Scheme::Euler => 1,
        }
    }

    /// Where the scheme's stability region meets the negative real axis.
    pub fn real_stability_limit(self) -> f64 {
        match self {
            Scheme::Rk4 => 2.785_293_563_405_282,
            Scheme::Euler => 2.0,
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SolverSection {
    #[serde(default)]
    pub scheme: Scheme,
    #[serde(default = "default_tau_max")]
    pub tau_max: f64,
    /// Multiplies every step; 0.5 halves them all (the grid of scale s is every other point of
    /// the grid of scale s/2).
    #[serde(default = "one")]
    pub step_scale: f64,
    /// |λ·dt| of the stiffest mode as a fraction of the scheme's real-axis stability limit.
    #[serde(default = "default_stability_fraction")]
    pub stability_fraction: f64,
    /// The same fraction at t0 and at each disturbance onset, where the stiff disturbance-observer
    /// transient starts; steps grow from there as that transient decays.
    #[serde(default = "default_start_fraction")]
    pub start_fraction: f64,
    /// Fixed step in τ = ln(T/(T + t0 − t)) before T instead of the derived schedule.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dtau: Option<f64>,
    /// Fixed step in t after T (and for the asymptotic protocol) instead of the derived one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dt: Option<f64>,
    #[serde(default = "default_t_end")]
    pub t_end: f64,
    #[serde(default = "default_record_interval")]
    pub record_interval: f64,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub checkpoints: Vec<f64>,
    #[serde(default = "default_max_steps")]
    pub max_steps: u64,
}

impl Default for SolverSection {
    fn default() -> Self {
        Self {
            scheme: Scheme::Rk4,
            tau_max: default_tau_max(),
            step_scale: 1.0,
            stability_fraction: default_stability_fraction(),
            start_fraction: default_start_fraction(),
            dtau: None,
            dt: None,
            t_end: default_t_end(),
            record_interval: default_record_interval(),
            checkpoints: Vec::new(),
            max_steps: default_max_steps(),
        }
    }
}

fn default_tau_max() -> f64 {
    25.0
}
pub(crate) fn default_stability_fraction() -> f64 {
    0.4
}
pub(crate) fn default_start_fraction() -> f64 {
    0.02
}
fn default_t_end() -> f64 {
    10.0
}
fn default_record_interval() -> f64 {
    0.01
}
fn default_max_steps() -> u64 {
    20_000_000
}

// ---------------------------------------------------------------------------------------------
// Validated scenario
// ---------------------------------------------------------------------------------------------

/// Gains and timing of the protocol.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Protocol {
    pub kind: ProtocolKind,
    /// The prescribed time T.
    pub t_prescribed: f64,
    pub t0: f64,
    pub h: f64,
    pub k1: f64,
    pub k2: f64,
    pub alpha: f64,
}

impl Protocol {
    /// t0 + T, where μ becomes singular.
    pub fn t_star(&self) -> f64 {
        self.t0 + self.t_prescribed
    }
}

/// Solver settings, validated.
#[derive(Debug, Clone, PartialEq)]
pub struct Solver {
    pub scheme: Scheme,
    pub tau_max: f64,
    pub step_scale: f64,
    pub stability_fraction: f64,
    pub start_fraction: f64,
    pub dtau: Option<f64>,
    pub dt: Option<f64>,
    pub t_end: f64,
    pub record_interval: f64,
    pub checkpoints: Vec<f64>,
    pub max_steps: u64,
}

/// One agent's initial values and disturbance.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AgentSetup {
    pub x0: Vec<f64>,
    pub xhat0: Vec<f64>,
    /// Exosystem state at the onset.
    pub d0: Vec<f64>,
    pub dhat0: Vec<f64>,
    /// `None`: σ_i = 0 for the whole run. `Some(t)`: σ_i = 1 from t on.
    pub onset: Option<f64>,
}

/// A scenario that passed validation.
#[derive(Debug, Clone)]
pub struct Scenario {
    pub name: String,
    pub description: String,
    pub graph: SignedGraph,
    pub dynamics: Dynamics,
    /// m×n output matrix.
    pub c: DMatrix<f64>,
    /// l×l exosystem matrix.
    pub q: DMatrix<f64>,
    /// n×l disturbance matrix.
    pub k: DMatrix<f64>,
    pub protocol: Protocol,
    pub agents: Vec<AgentSetup>,
    pub solver: Solver,
    pub spectra: Spectra,
    /// The file as given, with every drawn initial value made explicit: re-running it reproduces
    /// the run bit for bit.
    pub resolved: ScenarioFile,
}

impl Scenario {
    pub fn n_agents(&self) -> usize {
        self.graph.len()
    }
    pub fn n(&self) -> usize {
        self.c.ncols()
    }
    pub fn m(&self) -> usize {
        self.c.nrows()
    }
    pub fn l(&self) -> usize {
        self.q.nrows()
    }

    /// Is σ_i = 1 at any time for any agent?
    pub fn any_disturbance(&self) -> bool {
        self.agents.iter().any(|a| a.onset.is_some())
    }

    pub fn paper_example() -> Result<Self, ScenarioError> {
        Self::from_toml_str(PAPER_EXAMPLE, "<default: paper-example-1>")
    }

    pub fn load(path: &Path) -> Result<Self, ScenarioError> {
        let (file, origin) = read_file(Some(path))?;
        Self::from_file(file).map_err(|kind| ScenarioError { origin, kind })
    }

    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self, ScenarioError> {
        let wrap = |kind| ScenarioError {
            origin: origin.to_string(),
            kind,
        };
        let file: ScenarioFile = toml::from_str(text)
            .map_err(|e| wrap(ScenarioErrorKind::Syntax(one_paragraph(&e.to_string()))))?;
        Self::from_file(file).map_err(wrap)
    }

    pub fn from_file(file: ScenarioFile) -> Result<Self, ScenarioErrorKind> {
        validate(file, None)
    }

    /// The scenario of a resolved file ([`Self::resolved_toml`]) that was validated before,
    /// with the spectra computed then: everything is checked again except the spectra, whose
    /// ρ estimation is the costly part. `ptbc run` hands its coordinator the scenario this way,
    /// so both processes hold the same scenario without computing it twice.
    pub fn from_resolved_toml(
        text: &str,
        origin: &str,
        spectra: Spectra,
    ) -> Result<Self, ScenarioError> {
        let wrap = |kind| ScenarioError {
            origin: origin.to_string(),
            kind,
        };
        let file: ScenarioFile = toml::from_str(text)
            .map_err(|e| wrap(ScenarioErrorKind::Syntax(one_paragraph(&e.to_string()))))?;
        validate(file, Some(spectra)).map_err(wrap)
    }

    /// The resolved scenario as TOML (explicit initial values at full precision).
    pub fn resolved_toml(&self) -> String {
        toml::to_string(&self.resolved).unwrap_or_else(|e| format!("# not serialisable: {e}\n"))
    }
}

/// toml's messages span several lines with a source excerpt; keep the excerpt but on one
/// paragraph so a terminal user sees one block, and cut excerpt lines of absurd length (a
/// 100 kB line of brackets) so the message stays readable.
fn one_paragraph(message: &str) -> String {
    const MAX_LINE_CHARS: usize = 160;
    let lines: Vec<String> = message
        .lines()
        .map(str::trim_end)
        .filter(|l| !l.trim().is_empty())
        .map(|l| match l.char_indices().nth(MAX_LINE_CHARS) {
            Some((cut, _)) => format!("{}…", &l[..cut]),
            None => l.to_string(),
        })
        .collect();
    lines.join(" | ")
}

// ---------------------------------------------------------------------------------------------
// Validation
// ---------------------------------------------------------------------------------------------

fn check_finite(field: &str, v: f64) -> Result<(), ScenarioErrorKind> {
    if !v.is_finite() {
        return Err(invalid(field, format!("{v} is not a finite number")));
    }
    if v.abs() > MAX_MAGNITUDE {
        return Err(invalid(
            field,
            format!("{v:e} is beyond the supported magnitude {MAX_MAGNITUDE:e}"),
        ));
    }
    Ok(())
}

fn matrix(
    field: &str,
    rows: &[Vec<f64>],
    expect_rows: Option<(usize, &str)>,
    expect_cols: Option<(usize, &str)>,
) -> Result<DMatrix<f64>, ScenarioErrorKind> {
    if rows.is_empty() {
        return Err(invalid(field, "the matrix has no rows"));
    }
    let ncols = rows[0].len();
    if ncols == 0 {
        return Err(invalid(format!("{field}[0]"), "the row is empty"));
    }
    if let Some((r, why)) = expect_rows
        && rows.len() != r
    {
        return Err(invalid(
            field,
            format!("has {} rows but needs {r} ({why})", rows.len()),
        ));
    }
    for (i, row) in rows.iter().enumerate() {
        if row.len() != ncols {
            return Err(invalid(
                format!("{field}[{i}]"),
                format!(
                    "has {} entries but row 0 has {ncols}: every row needs the same length",
                    row.len()
                ),
            ));
        }
        for (j, &v) in row.iter().enumerate() {
            check_finite(&format!("{field}[{i}][{j}]"), v)?;
        }
    }
    if let Some((c, why)) = expect_cols
        && ncols != c
    {
        return Err(invalid(
            field,
            format!("has {ncols} columns but needs {c} ({why})"),
        ));
    }
    Ok(DMatrix::from_fn(rows.len(), ncols, |i, j| rows[i][j]))
}

fn agent_index(field: &str, id: usize, n_agents: usize) -> Result<usize, ScenarioErrorKind> {
    if id == 0 || id > n_agents {
        return Err(invalid(
            field,
            format!("agent {id} is out of range: agents are numbered 1..={n_agents}"),
        ));
    }
    Ok(id - 1)
}

fn vector(field: &str, v: &[f64], len: usize, what: &str) -> Result<Vec<f64>, ScenarioErrorKind> {
    if v.len() != len {
        return Err(invalid(
            field,
            format!("has {} entries but {what} has {len} components", v.len()),
        ));
    }
    for (k, &x) in v.iter().enumerate() {
        check_finite(&format!("{field}[{k}]"), x)?;
    }
    Ok(v.to_vec())
}

/// SplitMix64 (Steele, Lea & Flood 2014): a fixed, documented generator, so a seed means the same
/// initial values in every version of ptbc and can be reproduced outside it.
#[derive(Debug, Clone)]
pub struct SplitMix64(u64);

impl SplitMix64 {
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [lo, hi): the top 53 bits as a fraction.
    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        let u = (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64);
        lo + (hi - lo) * u
    }
}

/// The name is the default results directory, results/<name>: it must be one path component.
fn check_name(name: &str) -> Result<(), ScenarioErrorKind> {
    if name.trim().is_empty() {
        return Err(invalid("name", "must not be empty"));
    }
    let chars = name.chars().count();
    if chars > MAX_NAME_LEN {
        return Err(invalid(
            "name",
            format!("is {chars} characters long; at most {MAX_NAME_LEN}"),
        ));
    }
    if let Some(c) = name
        .chars()
        .find(|&c| c == '/' || c == '\\' || c.is_control())
    {
        return Err(invalid(
            "name",
            format!(
                "{name:?} contains {c:?}: the name is the results directory results/<name>, so it \
                 cannot hold path separators or control characters"
            ),
        ));
    }
    if name == "." || name == ".." {
        return Err(invalid(
            "name",
            format!("{name:?} is not a usable results directory name (results/<name>)"),
        ));
    }
    Ok(())
}

/// `known`: the spectra of this very file, computed by an earlier validation.
fn validate(file: ScenarioFile, known: Option<Spectra>) -> Result<Scenario, ScenarioErrorKind> {
    check_name(&file.name)?;
    let net = &file.network;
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

    // Edges.
    if net.edges.is_empty() {
        return Err(invalid(
            "network.edges",
            "no edges: the graph must be connected",
        ));
    }
    let mut edges = Vec::with_capacity(net.edges.len());
    let mut edge_signs = Vec::with_capacity(net.edges.len());
    let mut any_sign = false;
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
            None => edge_signs.push(1),
            Some(s @ (1 | -1)) => {
                any_sign = true;
                edge_signs.push(s as i8);
            }
            Some(s) => {
                return Err(invalid(
                    format!("{field}.sign"),
                    format!("{s}: a sign is +1 (cooperative) or -1 (antagonistic)"),
                ));
            }
        }
        edges.push(Edge {
            i,
            j,
            weight: spec.weight,
        });
    }

    // Groups.
    let groups = match &net.groups {
        None => None,
        Some(lists) => {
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
            Some(s)
        }
    };
    let signs_given = if any_sign || groups.is_none() {
        Some(edge_signs.as_slice())
    } else {
        None
    };
    let graph = SignedGraph::new(n_agents, edges, signs_given, groups.as_deref())?;

    // Dynamics and matrices.
    let fx = &file.dynamics.f;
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
        &file.dynamics.c,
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
    let q = matrix("exosystem.Q", &file.exosystem.q, None, None)?;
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
        &file.exosystem.k,
        Some((n, "n, the number of expressions in dynamics.f")),
        Some((l, "l, the size of exosystem.Q")),
    )?;

    // Protocol.
    let p = &file.protocol;
    for (name, v) in [
        ("protocol.T", p.t_prescribed),
        ("protocol.t0", p.t0),
        ("protocol.h", p.h),
        ("protocol.k1", p.k1),
        ("protocol.k2", p.k2),
        ("protocol.alpha", p.alpha),
    ] {
        check_finite(name, v)?;
    }
    if p.t_prescribed <= 0.0 {
        return Err(invalid(
            "protocol.T",
            format!(
                "{} ≤ 0: the prescribed time must be positive",
                p.t_prescribed
            ),
        ));
    }
    if p.h <= 2.0 {
        return Err(invalid(
            "protocol.h",
            format!(
                "{} ≤ 2: the exponent of μ(t) must exceed 2 (Theorem 1)",
                p.h
            ),
        ));
    }
    for (name, v) in [("protocol.k1", p.k1), ("protocol.alpha", p.alpha)] {
        if v <= 0.0 {
            return Err(invalid(name, format!("{v} ≤ 0: the gain must be positive")));
        }
    }
    if p.k2 < 0.0 {
        return Err(invalid(
            "protocol.k2",
            format!("{} < 0: the gain must not be negative", p.k2),
        ));
    }
    check_t_resolvable(p, file.solver.tau_max)?;
    let protocol = Protocol {
        kind: p.kind,
        t_prescribed: p.t_prescribed,
        t0: p.t0,
        h: p.h,
        k1: p.k1,
        k2: p.k2,
        alpha: p.alpha,
    };

    let solver = validate_solver(&file.solver, &protocol)?;

    // Initial values: every agent draws x0 then d0 in agent order, so the draw of one agent does
    // not depend on which others are given explicitly.
    let init = &file.initial;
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
    let mut rng = SplitMix64::new(init.seed);
    let mut agents: Vec<AgentSetup> = (0..n_agents)
        .map(|_| {
            let x0 = (0..n)
                .map(|_| rng.uniform(init.x_range[0], init.x_range[1]))
                .collect();
            let d0 = (0..l)
                .map(|_| rng.uniform(init.d_range[0], init.d_range[1]))
                .collect();
            AgentSetup {
                x0,
                xhat0: vec![0.0; n],
                d0,
                dhat0: vec![0.0; l],
                onset: file.disturbance.enabled.then_some(protocol.t0),
            }
        })
        .collect();
    let mut given_d0 = vec![None; n_agents];
    let mut seen_initial = vec![None; n_agents];
    for (k, a) in init.agents.iter().enumerate() {
        let field = format!("initial.agents[{k}]");
        let i = agent_index(&format!("{field}.id"), a.id, n_agents)?;
        if let Some(first) = seen_initial[i].replace(k) {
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

    let mut seen_dist = vec![None; n_agents];
    for (k, a) in file.disturbance.agents.iter().enumerate() {
        let field = format!("disturbance.agents[{k}]");
        let i = agent_index(&format!("{field}.id"), a.id, n_agents)?;
        if let Some(first) = seen_dist[i].replace(k) {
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
            check_onset(&format!("{field}.onset"), onset, &protocol, &solver)?;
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

    // ρ is estimated over initial.x_range widened to every agent's x0 and x̂0; the range is used
    // even when every value is explicit, so a resolved scenario has the same ρ, hence the same
    // clock, as the seeded one it came from.
    let mut box_lo = vec![init.x_range[0]; n];
    let mut box_hi = vec![init.x_range[1]; n];
    for a in &agents {
        for v in [&a.x0, &a.xhat0] {
            for (d, &x) in v.iter().enumerate() {
                box_lo[d] = box_lo[d].min(x);
                box_hi[d] = box_hi[d].max(x);
            }
        }
    }
    let spectra = match known {
        Some(s) => s,
        None => Spectra::new(&graph, &dynamics, &c, &q, &k, &box_lo, &box_hi)?,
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

    let resolved = resolve(&file, &agents);
    Ok(Scenario {
        spectra,
        name: file.name,
        description: file.description,
        graph,
        dynamics,
        c,
        q,
        k,
        protocol,
        agents,
        solver,
        resolved,
    })
}

/// ε = T·e^{−τ_max}: the pre-T stage ends at t0 + T − ε.
pub fn pre_t_gap(protocol: &Protocol, solver: &Solver) -> f64 {
    protocol.t_prescribed * (-solver.tau_max).exp()
}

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
    if protocol.kind == ProtocolKind::Prescribed {
        let eps = pre_t_gap(protocol, solver);
        let t_star = protocol.t_star();
        if onset > t_star - eps && onset < t_star {
            return Err(invalid(
                field,
                format!("{onset} falls in the last ε = {eps:e} s before T, which the clock skips"),
            ));
        }
    }
    Ok(())
}

/// Below this the last gap before T, ε = T·e^(−τ_max), loses double precision: near T the
/// steps are fractions of ε and the gain c is about k2·h/ε, so ε stays 2^52 times above the
/// smallest normal double (below it the grid collapses and the run shows nothing of the
/// protocol).
const MIN_PRE_T_GAP: f64 = f64::MIN_POSITIVE * 4_503_599_627_370_496.0;

/// The smallest T the clock resolves under the prescribed protocol: ε ≥ [`MIN_PRE_T_GAP`], and
/// T spans at least 128 units in the last place of t0 (or no grid lies between t0 and T).
pub fn min_resolvable_t(t0: f64, tau_max: f64) -> f64 {
    (MIN_PRE_T_GAP * tau_max.exp()).max(128.0 * f64::EPSILON * t0.abs())
}

/// `v` to three significant digits, rounded up (a limit the user can copy).
fn three_digits_up(v: f64) -> String {
    let exp = v.log10().floor();
    let mantissa = (v / 10f64.powf(exp) * 100.0).ceil() / 100.0;
    format!("{mantissa}e{exp}")
}

/// Refuses a prescribed time the clock cannot resolve ([`min_resolvable_t`]).
fn check_t_resolvable(p: &ProtocolSection, tau_max: f64) -> Result<(), ScenarioErrorKind> {
    if p.kind != ProtocolKind::Prescribed {
        return Ok(());
    }
    // A bad τ_max is reported by the solver section; the limit is then that of the default.
    let tau_max = if tau_max.is_finite() && tau_max > 0.0 {
        tau_max
    } else {
        default_tau_max()
    };
    // A τ_max that no T satisfies is the solver section's to report.
    if (-tau_max).exp() <= 64.0 * f64::EPSILON {
        return Ok(());
    }
    let t_min = min_resolvable_t(p.t0, tau_max);
    if p.t_prescribed >= t_min {
        return Ok(());
    }
    let why = if MIN_PRE_T_GAP * tau_max.exp() >= t_min {
        format!(
            "with solver.tau_max = {tau_max} the last step before T ends ε = T·e^(−τ_max) before \
             it, and below ε = {} steps and gains lose double precision",
            three_digits_up(MIN_PRE_T_GAP)
        )
    } else {
        format!("T must span 128 units in the last place of t0 = {}", p.t0)
    };
    let mut t = String::new();
    crate::results::push_f64(&mut t, p.t_prescribed);
    Err(invalid(
        "protocol.T",
        format!(
            "{t} is below what the clock can resolve: T must be at least {} ({why})",
            three_digits_up(t_min)
        ),
    ))
}

fn validate_solver(s: &SolverSection, p: &Protocol) -> Result<Solver, ScenarioErrorKind> {
    for (name, v) in [
        ("solver.tau_max", s.tau_max),
        ("solver.step_scale", s.step_scale),
        ("solver.stability_fraction", s.stability_fraction),
        ("solver.start_fraction", s.start_fraction),
        ("solver.t_end", s.t_end),
        ("solver.record_interval", s.record_interval),
    ] {
        check_finite(name, v)?;
    }
    if s.t_end <= p.t0 {
        return Err(invalid(
            "solver.t_end",
            format!(
                "{} ≤ t0 = {}: the run must end after it starts",
                s.t_end, p.t0
            ),
        ));
    }
    if s.tau_max <= 0.0 {
        return Err(invalid("solver.tau_max", format!("{} ≤ 0", s.tau_max)));
    }
    let eps = p.t_prescribed * (-s.tau_max).exp();
    let t_star = p.t_star();
    if p.kind == ProtocolKind::Prescribed
        && !(t_star - eps < t_star && eps > 64.0 * f64::EPSILON * t_star.abs().max(p.t_prescribed))
    {
        return Err(invalid(
            "solver.tau_max",
            format!(
                "{}: T − ε = T − {eps:e} is too close to T for double precision; use at most {:.0}",
                s.tau_max,
                (p.t_prescribed / (64.0 * f64::EPSILON * t_star.abs().max(p.t_prescribed)))
                    .ln()
                    .floor()
            ),
        ));
    }
    if s.step_scale <= 0.0 {
        return Err(invalid(
            "solver.step_scale",
            format!("{} ≤ 0", s.step_scale),
        ));
    }
    if !(s.stability_fraction > 0.0 && s.stability_fraction <= 1.0) {
        return Err(invalid(
            "solver.stability_fraction",
            format!("{} is outside (0, 1]", s.stability_fraction),
        ));
    }
    if s.step_scale * s.stability_fraction > 1.0 {
        return Err(invalid(
            "solver.step_scale",
            format!(
                "{} × stability_fraction = {} > 1: the derived steps would put the stiffest mode \
                 outside the scheme's stability region; use at most {}",
                s.step_scale,
                s.step_scale * s.stability_fraction,
                1.0 / s.stability_fraction
            ),
        ));
    }
    if !(s.start_fraction > 0.0 && s.start_fraction <= s.stability_fraction) {
        return Err(invalid(
            "solver.start_fraction",
            format!(
                "{} is outside (0, stability_fraction = {}]",
                s.start_fraction, s.stability_fraction
            ),
        ));
    }
    for (name, v) in [("solver.dtau", s.dtau), ("solver.dt", s.dt)] {
        if let Some(v) = v {
            check_finite(name, v)?;
            if v <= 0.0 {
                return Err(invalid(name, format!("{v} ≤ 0: a step must be positive")));
            }
        }
    }
    if s.record_interval <= 0.0 {
        return Err(invalid(
            "solver.record_interval",
            format!("{} ≤ 0", s.record_interval),
        ));
    }
    if s.max_steps == 0 {
        return Err(invalid(
            "solver.max_steps",
            "0: the run needs at least one step",
        ));
    }
    if s.max_steps > MAX_STEPS_LIMIT {
        return Err(invalid(
            "solver.max_steps",
            format!(
                "{} is beyond what ptbc supports ({MAX_STEPS_LIMIT}): the step schedule is held in \
                 memory, about 100 bytes a grid point",
                s.max_steps
            ),
        ));
    }
    let mut checkpoints = Vec::with_capacity(s.checkpoints.len());
    for (k, &t) in s.checkpoints.iter().enumerate() {
        let field = format!("solver.checkpoints[{k}]");
        check_finite(&field, t)?;
        if t <= p.t0 || t > s.t_end {
            return Err(invalid(
                field,
                format!(
                    "{t} is outside the run (t0, t_end] = ({}, {}]",
                    p.t0, s.t_end
                ),
            ));
        }
        if p.kind == ProtocolKind::Prescribed && t > t_star - eps && t < t_star {
            return Err(invalid(
                field,
                format!("{t} falls in the last ε = {eps:e} s before T, which the clock skips"),
            ));
        }
        checkpoints.push(t);
    }
    checkpoints.sort_by(f64::total_cmp);
    checkpoints.dedup();
    Ok(Solver {
        scheme: s.scheme,
        tau_max: s.tau_max,
        step_scale: s.step_scale,
        stability_fraction: s.stability_fraction,
        start_fraction: s.start_fraction,
        dtau: s.dtau,
        dt: s.dt,
        t_end: s.t_end,
        record_interval: s.record_interval,
        checkpoints,
        max_steps: s.max_steps,
    })
}

/// The scenario with every agent's initial values written out.
fn resolve(file: &ScenarioFile, agents: &[AgentSetup]) -> ScenarioFile {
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
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_example_loads() {
        let s = Scenario::paper_example().unwrap();
        assert_eq!(s.n_agents(), 10);
        assert_eq!((s.n(), s.m(), s.l()), (3, 2, 4));
        assert_eq!(s.graph.signs()[..5], [1, 1, 1, 1, -1]);
        for a in &s.agents {
            assert!(a.x0.iter().chain(&a.d0).all(|v| (-10.0..10.0).contains(v)));
            assert_eq!(a.onset, Some(0.0));
        }
    }

    #[test]
    fn resolved_scenario_round_trips_exactly() {
        let s = Scenario::paper_example().unwrap();
        let text = s.resolved_toml();
        let again = Scenario::from_toml_str(&text, "resolved").unwrap();
        assert_eq!(s.agents, again.agents);
        assert_eq!(s.resolved, again.resolved);
    }

    #[test]
    fn resolved_scenario_with_its_spectra() {
        let s = Scenario::paper_example().unwrap();
        let again = Scenario::from_resolved_toml(&s.resolved_toml(), "resolved", s.spectra.clone())
            .unwrap();
        assert_eq!(s.agents, again.agents);
        assert_eq!(s.resolved, again.resolved);
        assert_eq!(s.resolved_toml(), again.resolved_toml());
        assert_eq!(format!("{:?}", s.spectra), format!("{:?}", again.spectra));
        let e = Scenario::from_resolved_toml("name = 1", "x", s.spectra.clone()).unwrap_err();
        assert!(e.to_string().contains('x'), "{e}");
    }

    #[test]
    fn splitmix_reference_values() {
        // First outputs for seed 1234567 from the reference implementation (Vigna's splitmix64.c).
        let mut r = SplitMix64::new(1234567);
        assert_eq!(r.next_u64(), 6457827717110365317);
        assert_eq!(r.next_u64(), 3203168211198807973);
    }
}

/// A `--disturb AGENT[@ONSET][=d1,d2,...]` request from the command line.
#[derive(Debug, Clone, PartialEq)]
pub struct DisturbanceOverride {
    /// 1-based.
    pub agent: usize,
    pub onset: Option<f64>,
    pub d0: Option<Vec<f64>>,
}

impl std::str::FromStr for DisturbanceOverride {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let (head, d0) = match s.split_once('=') {
            Some((h, v)) => (h, Some(v)),
            None => (s, None),
        };
        let (agent, onset) = match head.split_once('@') {
            Some((a, t)) => (a, Some(t)),
            None => (head, None),
        };
        let agent: usize = agent.trim().parse().map_err(|_| {
            format!("`{s}`: the agent must be a positive integer (AGENT[@ONSET][=d1,d2,...])")
        })?;
        if agent == 0 {
            return Err(format!("`{s}`: agents are numbered from 1"));
        }
        let onset = onset
            .map(|t| {
                t.trim()
                    .parse::<f64>()
                    .ok()
                    .filter(|v| v.is_finite())
                    .ok_or_else(|| format!("`{s}`: the onset `{t}` is not a finite number"))
            })
            .transpose()?;
        let d0 = d0
            .map(|v| {
                v.split(',')
                    .map(|x| {
                        x.trim()
                            .parse::<f64>()
                            .ok()
                            .filter(|v| v.is_finite())
                            .ok_or_else(|| {
                                format!(
                                    "`{s}`: `{x}` in the exosystem state is not a finite number"
                                )
                            })
                    })
                    .collect::<Result<Vec<f64>, String>>()
            })
            .transpose()?;
        Ok(Self { agent, onset, d0 })
    }
}

impl std::fmt::Display for DisturbanceOverride {
    /// The `--disturb` text this parses from (f64 `Display` round-trips exactly).
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}", self.agent)?;
        if let Some(t) = self.onset {
            write!(f, "@{t}")?;
        }
        if let Some(d) = &self.d0 {
            let parts: Vec<String> = d.iter().map(|v| v.to_string()).collect();
            write!(f, "={}", parts.join(","))?;
        }
        Ok(())
    }
}

/// Applies `--no-disturbance` and `--disturb` to a scenario file before validation, so their
/// values are validated like the file's own (agent range, onset range, length of d0).
pub fn apply_disturbance_overrides(
    file: &mut ScenarioFile,
    no_disturbance: bool,
    overrides: &[DisturbanceOverride],
) {
    if no_disturbance {
        file.disturbance.enabled = false;
        file.disturbance.agents.clear();
    }
    for o in overrides {
        file.disturbance.agents.retain(|a| a.id != o.agent);
        if o.d0.is_some() {
            for a in &mut file.initial.agents {
                if a.id == o.agent {
                    a.d0 = None;
                }
            }
        }
        file.disturbance.agents.push(DisturbanceAgent {
            id: o.agent,
            sigma: Some(true),
            onset: o.onset,
            d0: o.d0.clone(),
        });
    }
}

/// Reads a scenario file without validating it (`None`: the embedded paper example).
pub fn read_file(path: Option<&Path>) -> Result<(ScenarioFile, String), ScenarioError> {
    let (text, origin) = match path {
        None => (
            PAPER_EXAMPLE.to_string(),
            "<default: paper-example-1>".to_string(),
        ),
        Some(p) => {
            let origin = p.display().to_string();
            let wrap = |kind| ScenarioError {
                origin: origin.clone(),
                kind,
            };
            let meta = std::fs::metadata(p).map_err(|e| wrap(e.into()))?;
            if meta.len() > MAX_SCENARIO_BYTES {
                return Err(wrap(ScenarioErrorKind::TooLarge { size: meta.len() }));
            }
            // At most one byte past the limit: a device or a pipe (/dev/zero) reports size 0
            // and would otherwise be read until memory runs out.
            let mut bytes = Vec::new();
            std::fs::File::open(p)
                .and_then(|f| f.take(MAX_SCENARIO_BYTES + 1).read_to_end(&mut bytes))
                .map_err(|e| wrap(e.into()))?;
            if bytes.len() as u64 > MAX_SCENARIO_BYTES {
                return Err(wrap(ScenarioErrorKind::Io(std::io::Error::other(format!(
                    "it holds more than {MAX_SCENARIO_BYTES} bytes, the limit for a scenario file"
                )))));
            }
            let text = String::from_utf8(bytes).map_err(|e| {
                wrap(ScenarioErrorKind::NotText {
                    offset: e.utf8_error().valid_up_to(),
                })
            })?;
            (text, origin)
        }
    };
    let file: ScenarioFile = toml::from_str(&text).map_err(|e| ScenarioError {
        origin: origin.clone(),
        kind: ScenarioErrorKind::Syntax(one_paragraph(&e.to_string())),
    })?;
    Ok((file, origin))
}
