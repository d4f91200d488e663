//! The scenario file format: the TOML tables and keys (docs/model.md §1–§7 and the solver), as
//! serde structures, with their defaults. Nothing here is validated; see the sibling modules.

use serde::{Deserialize, Serialize};

/// A scenario file as written, one field per top-level key or table.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ScenarioFile {
    /// The scenario's name, also the default results directory `results/<name>`.
    pub name: String,
    /// Free text, copied into the result files.
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub description: String,
    /// `[network]`: the signed graph.
    pub network: NetworkSection,
    /// `[dynamics]`: f and C.
    pub dynamics: DynamicsSection,
    /// `[exosystem]`: Q and K.
    pub exosystem: ExosystemSection,
    /// `[protocol]`: the gains and the prescribed time.
    pub protocol: ProtocolSection,
    /// `[initial]`: seeded and explicit initial values.
    #[serde(default)]
    pub initial: InitialSection,
    /// `[disturbance]`: which agents are disturbed, from when on.
    #[serde(default)]
    pub disturbance: DisturbanceSection,
    /// `[solver]`: the scheme and the step schedule.
    #[serde(default)]
    pub solver: SolverSection,
    /// `[links]`: sampled, delayed and lossy links, switching edges (docs/model.md §10–§11).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub links: Option<LinksSection>,
}

/// `[network]`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct NetworkSection {
    /// N, the number of agents (numbered 1..=N).
    pub agents: usize,
    /// The two groups [V1, V2] of 1-based agent ids; derived from the edge signs when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub groups: Option<Vec<Vec<usize>>>,
    /// The undirected edges.
    pub edges: Vec<EdgeSpec>,
}

/// One undirected edge of `network.edges`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct EdgeSpec {
    /// The two 1-based agent ids it joins.
    #[serde(deserialize_with = "exactly_two")]
    pub between: [usize; 2],
    /// The weight a_ij > 0; default 1.
    #[serde(default = "one")]
    pub weight: f64,
    /// +1 (cooperative) or -1 (antagonistic); from the groups when absent.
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

/// `[dynamics]`: ẋ = f(x) + u + ω, y = C·x.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct DynamicsSection {
    /// One expression per state component, in x1…xn.
    pub f: Vec<String>,
    /// The m×n output matrix, row by row.
    #[serde(rename = "C")]
    pub c: Vec<Vec<f64>>,
    /// Agents with their own f (`[[dynamics.agents]]`, docs/model.md §11.2).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub agents: Vec<DynamicsAgent>,
}

/// One agent's own f (`dynamics.agents`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct DynamicsAgent {
    /// 1-based agent id.
    pub id: usize,
    /// n expressions in x1…xn, used by this agent instead of `dynamics.f`.
    pub f: Vec<String>,
}

/// `[links]`: the defaults of every directed link j → i, and the overrides (docs/model.md §10.1).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Default)]
#[serde(deny_unknown_fields)]
pub struct LinksSection {
    /// Seconds, of the sender; 0 = continuous.
    #[serde(default)]
    pub sample_period: f64,
    /// Seconds, constant; > 0 needs a sampled sender.
    #[serde(default)]
    pub delay: f64,
    /// Probability in [0, 1); > 0 needs a sampled sender.
    #[serde(default)]
    pub loss: f64,
    /// Seed of the loss decisions; default `initial.seed` (the resolved scenario writes it out).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    /// Per-sender sample periods.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub agents: Vec<LinkAgent>,
    /// Per-edge or per-direction overrides.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub edges: Vec<LinkEdge>,
}

/// `links.agents`: the sample period of one sender.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LinkAgent {
    /// 1-based agent id.
    pub id: usize,
    /// Seconds; 0 = continuous.
    pub sample_period: f64,
}

/// `links.edges`: overrides of one edge (`between`, both directions) or of one direction
/// (`from`/`to`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Default)]
#[serde(deny_unknown_fields)]
pub struct LinkEdge {
    /// The edge, both directions.
    #[serde(
        default,
        skip_serializing_if = "Option::is_none",
        deserialize_with = "some_exactly_two"
    )]
    pub between: Option<[usize; 2]>,
    /// The sender of one direction.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub from: Option<usize>,
    /// The receiver of one direction.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub to: Option<usize>,
    /// Seconds.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub delay: Option<f64>,
    /// Probability in [0, 1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub loss: Option<f64>,
    /// Half-open intervals [a, b) on which the edge exists; only with `between`. Pairs are
    /// checked by validation (a fixed-size array would drop extra entries without a word).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub active: Option<Vec<Vec<f64>>>,
}

/// [`exactly_two`] for an optional key.
fn some_exactly_two<'de, D, T>(d: D) -> Result<Option<[T; 2]>, D::Error>
where
    D: serde::Deserializer<'de>,
    T: Deserialize<'de>,
{
    exactly_two(d).map(Some)
}

/// `[exosystem]`: ḋ = Q·d, ω = K·d.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ExosystemSection {
    /// The l×l exosystem matrix, row by row.
    #[serde(rename = "Q")]
    pub q: Vec<Vec<f64>>,
    /// The n×l disturbance matrix, row by row.
    #[serde(rename = "K")]
    pub k: Vec<Vec<f64>>,
}

/// Which protocol the agents run.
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
    /// The name in scenario files (`prescribed`, `asymptotic`).
    pub fn as_str(self) -> &'static str {
        match self {
            ProtocolKind::Prescribed => "prescribed",
            ProtocolKind::Asymptotic => "asymptotic",
        }
    }
}

/// `[protocol]`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ProtocolSection {
    /// Prescribed-time or asymptotic protocol.
    #[serde(default)]
    pub kind: ProtocolKind,
    /// The prescribed time T (key `T`).
    #[serde(rename = "T")]
    pub t_prescribed: f64,
    /// The start time t0.
    #[serde(default)]
    pub t0: f64,
    /// The exponent h of μ(t).
    pub h: f64,
    /// The constant part k1 of c(t).
    pub k1: f64,
    /// The weight k2 of μ̇/μ in c(t).
    pub k2: f64,
    /// The consensus gain α.
    pub alpha: f64,
    /// What the protocol does after t0 + T (key `after_T`): `hold_k1` (default) or `repeat`,
    /// validated into [`AfterT`]. Kept as the text given so that an unknown value is reported
    /// in one line naming the key.
    #[serde(rename = "after_T", default, skip_serializing_if = "Option::is_none")]
    pub after_t: Option<String>,
}

/// What the prescribed-time protocol does after t0 + T (docs/model.md §3).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum AfterT {
    /// μ = 1 from t0 + T on: c = k1 for the rest of the run (the paper's protocol).
    #[default]
    HoldK1,
    /// A new window of length T starts at every t0 + kT: μ restarts from 1 and the clock its
    /// τ-keyed grid.
    Repeat,
}

impl AfterT {
    /// The name in scenario files (`hold_k1`, `repeat`).
    pub fn as_str(self) -> &'static str {
        match self {
            AfterT::HoldK1 => "hold_k1",
            AfterT::Repeat => "repeat",
        }
    }
}

/// `[initial]`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct InitialSection {
    /// Seed of the SplitMix64 draw of every value not given explicitly.
    #[serde(default = "default_seed")]
    pub seed: u64,
    /// Range of the drawn x_i(t0) components.
    #[serde(default = "default_range", deserialize_with = "exactly_two")]
    pub x_range: [f64; 2],
    /// Range of the drawn d_i components.
    #[serde(default = "default_range", deserialize_with = "exactly_two")]
    pub d_range: [f64; 2],
    /// Explicit values of single agents.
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

/// Explicit initial values of one agent (`initial.agents`); what is absent is drawn (x0, d0) or
/// zero (xhat0, dhat0).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Default)]
#[serde(deny_unknown_fields)]
pub struct InitialAgent {
    /// 1-based agent id.
    pub id: usize,
    /// x_i(t0), n components.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub x0: Option<Vec<f64>>,
    /// d_i at the onset, l components.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub d0: Option<Vec<f64>>,
    /// x̂_i(t0), n components.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub xhat0: Option<Vec<f64>>,
    /// d̂_i(t0), l components.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dhat0: Option<Vec<f64>>,
}

/// `[disturbance]`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct DisturbanceSection {
    /// σ_i for every agent not listed in `agents`.
    #[serde(default = "yes")]
    pub enabled: bool,
    /// Agents configured one by one.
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

/// The disturbance of one agent (`disturbance.agents`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Default)]
#[serde(deny_unknown_fields)]
pub struct DisturbanceAgent {
    /// 1-based agent id.
    pub id: usize,
    /// σ_i; default true.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sigma: Option<bool>,
    /// σ_i switches from 0 to 1 here; default t0.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub onset: Option<f64>,
    /// Exosystem state d_i at the onset.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub d0: Option<Vec<f64>>,
}

/// The integration scheme.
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
    /// The name in scenario files (`rk4`, `euler`).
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

    /// Order of convergence.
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

/// `[solver]`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SolverSection {
    /// The integration scheme.
    #[serde(default)]
    pub scheme: Scheme,
    /// The pre-T stage ends at τ = tau_max, ε = T·e^{−τ_max} before T.
    #[serde(default = "default_tau_max")]
    pub tau_max: f64,
    /// Relative error the run's step scale is chosen to meet (docs/model.md §8, "Tolerance"):
    /// the run's error estimate, `overall_relative`, at most this. Not used when `step_scale`
    /// is given.
    #[serde(default = "default_tolerance")]
    pub tolerance: f64,
    /// Multiplies every step; 0.5 halves them all (the grid of scale s is every other point of
    /// the grid of scale s/2). Given, it is used as it is and `tolerance` is not; absent, the
    /// scale is chosen to meet `tolerance`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub step_scale: Option<f64>,
    /// With `step_scale`, the scale of the steps after T instead (the prescribed protocol with
    /// `after_T = "hold_k1"` only: the segment of constant c after the jump); `step_scale` is
    /// then the scale before T. The tolerance's choice states it when it chose a scale of its
    /// own for that segment (docs/model.md §8, "Tolerance").
    #[serde(
        default,
        rename = "post_T_step_scale",
        skip_serializing_if = "Option::is_none"
    )]
    pub post_t_step_scale: Option<f64>,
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
    /// End of the run.
    #[serde(default = "default_t_end")]
    pub t_end: f64,
    /// trajectory.csv gets the first grid point at or after each multiple of this.
    #[serde(default = "default_record_interval")]
    pub record_interval: f64,
    /// Times the grid must contain exactly (and records).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub checkpoints: Vec<f64>,
    /// Budget of steps; a schedule that needs more is refused before the run.
    #[serde(default = "default_max_steps")]
    pub max_steps: u64,
}

impl Default for SolverSection {
    fn default() -> Self {
        Self {
            scheme: Scheme::Rk4,
            tau_max: default_tau_max(),
            tolerance: default_tolerance(),
            step_scale: None,
            post_t_step_scale: None,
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

pub(super) fn default_tau_max() -> f64 {
    25.0
}
/// `solver.tolerance` by default: the paper example's grid meets it with the default steps
/// (estimate 7.7e-9), so its run is what it was before there was a tolerance.
pub const DEFAULT_TOLERANCE: f64 = 1e-8;
fn default_tolerance() -> f64 {
    DEFAULT_TOLERANCE
}
fn default_stability_fraction() -> f64 {
    0.4
}
fn default_start_fraction() -> f64 {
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
