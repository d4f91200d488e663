//! One agent's numerics: its configuration (what the coordinator hands an agent process) and the
//! stage-by-stage integrator of its plant, exosystem, state observer, disturbance observer and
//! protocol (docs/model.md §2–§4). The same code runs inside `ptbc-agent` and in the in-process
//! reference, so the two agree bit for bit.
//!
//! Per grid point an agent does: `begin(entry)`; with sampled or switching links (docs/model.md
//! §10.5) it offers its own sample if `sample_index(t)` says it takes one, receives its sampled
//! neighbours' samples (`push_sample`, at least up to `required_sample`) and calls
//! `apply_links(entry)`, which fixes the held values and the activity for the whole step. Then,
//! for each stage s of the step: publish `stage_xhat()` (continuous senders only), receive the
//! continuous neighbours' stage-s estimates into `neighbour_xhat_mut()` (slots with
//! `exchanges_stages(slot)`; the in-process network uses `receive_stage_xhat`), call
//! `evaluate(entry, s)`. Stage 0 is evaluated at the grid point
//! itself and fills the telemetry for that point.

use crate::clock::{ClockEntry, StepKind};
use crate::expr::{Dynamics, ExprError};
use crate::links::{DirectedLink, HeldCounts, HeldLinks, LinkError, LinkTiming};
use crate::scenario::{AgentSetup, Scenario, Scheme};
use serde::{Deserialize, Serialize};
use small::{CAP, SmallModel, SmallVectors, StageInputs};
use thiserror::Error;

mod small;

/// A neighbour as agent i sees it: index, a_ij and s_ij.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct NeighbourLink {
    /// The neighbour j, 0-based.
    pub agent: usize,
    /// a_ij > 0.
    pub weight: f64,
    /// s_ij = ±1: cooperative or antagonistic.
    pub sign: f64,
}

/// Everything agent i needs to run; serialisable so the coordinator can send it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AgentConfig {
    /// 0-based.
    pub id: usize,
    /// s_i: +1 in V1, −1 in V2.
    pub group_sign: i8,
    /// State dimension.
    pub n: usize,
    /// Output dimension.
    pub m: usize,
    /// Exosystem dimension.
    pub l: usize,
    /// The expressions of f, compiled by the agent.
    pub f: Vec<String>,
    /// m×n, row-major.
    pub c: Vec<f64>,
    /// l×l, row-major.
    pub q: Vec<f64>,
    /// n×l, row-major.
    pub k: Vec<f64>,
    /// The consensus gain α.
    pub alpha: f64,
    /// The agent's neighbours, in the order their estimates are exchanged.
    pub neighbours: Vec<NeighbourLink>,
    /// The integration scheme.
    pub scheme: Scheme,
    /// Initial values and disturbance.
    pub setup: AgentSetup,
    /// Sampled or switching links; `None`: every link continuous and always there (§4 exactly).
    /// (Always written: the configuration travels in bincode, which cannot skip fields.)
    #[serde(default)]
    pub links: Option<AgentLinks>,
}

/// What agent i knows of its links (docs/model.md §10): its own sample period and the links
/// into it, from which it decides every arrival and loss itself.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AgentLinks {
    /// The run's time frame.
    pub timing: LinkTiming,
    /// The seed of the loss decisions.
    pub seed: u64,
    /// This agent's Ts as a sender; 0 = continuous.
    pub sample_period: f64,
    /// The link from each neighbour, in the order of `neighbours`.
    pub incoming: Vec<DirectedLink>,
    /// x̂_j(t0) of each neighbour, n values each: held until its first sample arrives.
    pub initial: Vec<f64>,
}

fn row_major(m: &nalgebra::DMatrix<f64>) -> Vec<f64> {
    (0..m.nrows())
        .flat_map(|i| (0..m.ncols()).map(move |j| (i, j)))
        .map(|(i, j)| m[(i, j)])
        .collect()
}

impl AgentConfig {
    /// The configuration of agent `id` (0-based) of a validated scenario.
    pub fn from_scenario(s: &Scenario, id: usize) -> Self {
        let neighbours = s.graph.neighbours(id);
        let links = (!s.links.is_continuous()).then(|| {
            let incoming: Vec<DirectedLink> = neighbours
                .iter()
                .filter_map(|nb| s.links.link(nb.agent, id).cloned())
                .collect();
            AgentLinks {
                timing: *s.links.timing(),
                seed: s.links.seed(),
                sample_period: s.links.sample_period(id),
                initial: incoming
                    .iter()
                    .flat_map(|l| s.agents[l.sender].xhat0.iter().copied())
                    .collect(),
                incoming,
            }
        });
        Self {
            id,
            group_sign: s.graph.signs()[id],
            n: s.n(),
            m: s.m(),
            l: s.l(),
            f: s.dynamics_of(id).texts().to_vec(),
            c: row_major(&s.c),
            q: row_major(&s.q),
            k: row_major(&s.k),
            alpha: s.protocol.alpha,
            neighbours: s
                .graph
                .neighbours(id)
                .iter()
                .map(|nb| NeighbourLink {
                    agent: nb.agent,
                    weight: nb.weight,
                    sign: nb.sign,
                })
                .collect(),
            scheme: s.solver.scheme,
            setup: s.agents[id].clone(),
            links,
        }
    }
}

/// Offsets of one agent's telemetry record: y, ŷ (m each), x, x̂, u, ω, ω̂ (n each).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TelemetryLayout {
    /// State dimension.
    pub n: usize,
    /// Output dimension.
    pub m: usize,
}

impl TelemetryLayout {
    /// The blocks in order, as run.json describes them to outside readers.
    pub const DESCRIPTION: &'static str = "y(m) yhat(m) x(n) xhat(n) u(n) w(n) what(n)";

    /// The layout of the scenario's agents.
    pub fn of(scenario: &Scenario) -> Self {
        Self {
            n: scenario.n(),
            m: scenario.m(),
        }
    }

    /// The blocks of a record in order, with their lengths (the names of trajectory.csv's
    /// columns and of non-finite values).
    pub fn blocks(&self) -> [(&'static str, usize); 7] {
        let (n, m) = (self.n, self.m);
        [
            ("y", m),
            ("yhat", m),
            ("x", n),
            ("xhat", n),
            ("u", n),
            ("w", n),
            ("what", n),
        ]
    }

    /// Values in one record.
    pub fn len(&self) -> usize {
        2 * self.m + 5 * self.n
    }
    /// Whether a record has no values (never for a valid scenario).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// y, the output.
    pub fn y<'a>(&self, r: &'a [f64]) -> &'a [f64] {
        &r[..self.m]
    }
    /// ŷ = C·x̂.
    pub fn yhat<'a>(&self, r: &'a [f64]) -> &'a [f64] {
        &r[self.m..2 * self.m]
    }
    fn block<'a>(&self, r: &'a [f64], k: usize) -> &'a [f64] {
        let o = 2 * self.m + k * self.n;
        &r[o..o + self.n]
    }
    /// x, the state.
    pub fn x<'a>(&self, r: &'a [f64]) -> &'a [f64] {
        self.block(r, 0)
    }
    /// x̂, the state estimate.
    pub fn xhat<'a>(&self, r: &'a [f64]) -> &'a [f64] {
        self.block(r, 1)
    }
    /// u, the control.
    pub fn u<'a>(&self, r: &'a [f64]) -> &'a [f64] {
        self.block(r, 2)
    }
    /// ω = K·d, the disturbance.
    pub fn w<'a>(&self, r: &'a [f64]) -> &'a [f64] {
        self.block(r, 3)
    }
    /// ω̂ = K·d̂, its estimate.
    pub fn what<'a>(&self, r: &'a [f64]) -> &'a [f64] {
        self.block(r, 4)
    }
}

/// Why an agent cannot take a step.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum StepError {
    /// A quantity overflowed or became NaN.
    #[error(
        "agent {agent}: {quantity}[{component}] became {value} at step {step} (t = {t}); \
         the run cannot continue"
    )]
    NonFinite {
        /// 0-based agent.
        agent: usize,
        /// Grid point.
        step: u64,
        /// Its time.
        t: f64,
        /// Which quantity (`x`, `xhat`, `u`, …).
        quantity: &'static str,
        /// Which component of it.
        component: usize,
        /// The value it took.
        value: f64,
    },
    /// `evaluate` was called with a stage the entry does not have.
    #[error("agent {agent}: stage {stage} is not a stage of a {kind:?} entry")]
    BadStage {
        /// 0-based agent.
        agent: usize,
        /// The stage asked for.
        stage: usize,
        /// The entry's kind.
        kind: StepKind,
    },
    /// A sample came out of order, was missing when due, or arrived between grid points.
    #[error("agent {agent}: {source}")]
    Link {
        /// 1-based agent.
        agent: usize,
        /// What went wrong.
        source: LinkError,
    },
}

/// Why a configuration cannot make an agent.
#[derive(Debug, Error)]
pub enum AgentConfigError {
    /// An expression of f does not compile (the error, and the 0-based agent).
    #[error("agent {agent}: {0}", agent = .1 + 1)]
    Expr(ExprError, usize),
    /// The link settings do not fit the agent.
    #[error("agent {agent}: {0}", agent = .1 + 1)]
    Links(LinkError, usize),
    /// A matrix or vector has the wrong number of values.
    #[error("agent {agent}: configuration field {field} has {got} values, expected {want}", agent = .agent + 1)]
    Shape {
        /// 0-based agent.
        agent: usize,
        /// The configuration field.
        field: &'static str,
        /// Values it has.
        got: usize,
        /// Values it needs.
        want: usize,
    },
}

/// The integrator of one agent.
#[derive(Debug, Clone)]
pub struct AgentStepper {
    id: usize,
    n: usize,
    m: usize,
    l: usize,
    c: Vec<f64>,
    q: Vec<f64>,
    k: Vec<f64>,
    alpha: f64,
    weights: Vec<f64>,
    /// a_ij(t) of the current grid point: `weights`, with 0 for inactive edges.
    weights_now: Vec<f64>,
    signs: Vec<f64>,
    links: Option<LinkState>,
    f: Dynamics,
    scheme: Scheme,
    onset: Option<f64>,
    d0: Vec<f64>,
    dhat0: Vec<f64>,
    active: bool,
    /// [x, x̂, d, d̂] at the current grid point.
    z: Vec<f64>,
    /// The state the current stage is evaluated at, followed by CAP zeros (the small
    /// derivative reads CAP values from each vector's start).
    stage_state: Vec<f64>,
    /// Stage derivatives k0..k3, each the length of z followed by CAP spare values (the small
    /// derivative stores CAP values from each vector's start): k_s at s·(len + CAP).
    slopes: Vec<f64>,
    /// The neighbours' x̂, n values at each multiple of `neighbour_stride`, followed by CAP
    /// zeros.
    neighbour_xhat: Vec<f64>,
    /// CAP for the small derivative (a slot is copied with one fixed-size copy, its padding
    /// lanes masked when read), n otherwise.
    neighbour_stride: usize,
    telemetry: Vec<f64>,
    scratch: Scratch,
    /// The fixed-size derivative when n, m, l ≤ CAP (module `small`), with its vectors.
    small: Option<SmallModel>,
    small_vectors: SmallVectors,
}

/// The sampled and switching links of a receiver.
#[derive(Debug, Clone)]
struct LinkState {
    held: HeldLinks,
    timing: LinkTiming,
    /// This agent's Ts as a sender.
    sample_period: f64,
    /// Per slot: the neighbour samples (held values) instead of exchanging stage estimates.
    sampled: Vec<bool>,
}

#[derive(Debug, Clone)]
struct Scratch {
    fx: Vec<f64>,
    fxhat: Vec<f64>,
    w: Vec<f64>,
    what: Vec<f64>,
    y: Vec<f64>,
    yhat: Vec<f64>,
    u: Vec<f64>,
    expr: Vec<f64>,
}

impl AgentStepper {
    /// The agent of a configuration, at its initial values.
    pub fn new(cfg: &AgentConfig) -> Result<Self, AgentConfigError> {
        let (n, m, l) = (cfg.n, cfg.m, cfg.l);
        let shape = |field, got, want| {
            if got == want {
                Ok(())
            } else {
                Err(AgentConfigError::Shape {
                    agent: cfg.id,
                    field,
                    got,
                    want,
                })
            }
        };
        shape("f", cfg.f.len(), n)?;
        shape("c", cfg.c.len(), m * n)?;
        shape("q", cfg.q.len(), l * l)?;
        shape("k", cfg.k.len(), n * l)?;
        shape("x0", cfg.setup.x0.len(), n)?;
        shape("xhat0", cfg.setup.xhat0.len(), n)?;
        shape("d0", cfg.setup.d0.len(), l)?;
        shape("dhat0", cfg.setup.dhat0.len(), l)?;
        let f = Dynamics::compile(&cfg.f).map_err(|e| AgentConfigError::Expr(e, cfg.id))?;
        let links = match &cfg.links {
            Some(l) => {
                shape("links.incoming", l.incoming.len(), cfg.neighbours.len())?;
                let held =
                    HeldLinks::new(l.timing, l.seed, cfg.id, l.incoming.clone(), &l.initial, n)
                        .map_err(|e| AgentConfigError::Links(e, cfg.id))?;
                Some(LinkState {
                    sampled: l.incoming.iter().map(DirectedLink::is_sampled).collect(),
                    held,
                    timing: l.timing,
                    sample_period: l.sample_period,
                })
            }
            None => None,
        };
        let len = 2 * n + 2 * l;
        let mut z = vec![0.0; len];
        z[..n].copy_from_slice(&cfg.setup.x0);
        z[n..2 * n].copy_from_slice(&cfg.setup.xhat0);
        let deg = cfg.neighbours.len();
        let small = SmallModel::new((&cfg.c, &cfg.k, &cfg.q), n, m, l);
        let neighbour_stride = if small.is_some() { CAP } else { n };
        let scratch = Scratch {
            fx: vec![0.0; n],
            fxhat: vec![0.0; n],
            w: vec![0.0; n],
            what: vec![0.0; n],
            y: vec![0.0; m],
            yhat: vec![0.0; m],
            u: vec![0.0; n],
            expr: vec![0.0; f.scratch_len()],
        };
        Ok(Self {
            id: cfg.id,
            n,
            m,
            l,
            c: cfg.c.clone(),
            q: cfg.q.clone(),
            k: cfg.k.clone(),
            alpha: cfg.alpha,
            weights: cfg.neighbours.iter().map(|nb| nb.weight).collect(),
            weights_now: cfg.neighbours.iter().map(|nb| nb.weight).collect(),
            signs: cfg.neighbours.iter().map(|nb| nb.sign).collect(),
            links,
            f,
            scheme: cfg.scheme,
            onset: cfg.setup.onset,
            d0: cfg.setup.d0.clone(),
            dhat0: cfg.setup.dhat0.clone(),
            active: false,
            stage_state: z.iter().copied().chain([0.0; CAP]).collect(),
            z,
            slopes: vec![0.0; 4 * (len + CAP)],
            neighbour_xhat: vec![0.0; deg * neighbour_stride + CAP],
            neighbour_stride,
            telemetry: vec![0.0; TelemetryLayout { n, m }.len()],
            scratch,
            small,
            small_vectors: SmallVectors::default(),
        })
    }

    /// The agent's index, 0-based.
    pub fn id(&self) -> usize {
        self.id
    }

    /// The layout of its telemetry records.
    pub fn layout(&self) -> TelemetryLayout {
        TelemetryLayout {
            n: self.n,
            m: self.m,
        }
    }

    /// Exchanges needed at this grid point.
    pub fn stages(&self, entry: &ClockEntry) -> usize {
        match entry.kind {
            StepKind::Step => self.scheme.stages(),
            StepKind::Jump | StepKind::Final => 1,
        }
    }

    /// Is σ_i = 1 now?
    pub fn disturbance_active(&self) -> bool {
        self.active
    }

    /// Starts grid point `entry`: switches the disturbance on at its onset.
    pub fn begin(&mut self, entry: &ClockEntry) {
        if !self.active && self.onset.is_some_and(|t_on| entry.t >= t_on) {
            self.active = true;
            let (n, l) = (self.n, self.l);
            self.z[2 * n..2 * n + l].copy_from_slice(&self.d0);
            self.z[2 * n + l..].copy_from_slice(&self.dhat0);
        }
        self.stage_state[..self.z.len()].copy_from_slice(&self.z);
    }

    /// The index of the sample this agent takes at grid time `t` (its x̂ there, `sample_value`),
    /// if it is a sampled sender and `t` is one of its sampling instants.
    pub fn sample_index(&self, t: f64) -> Option<u64> {
        let l = self.links.as_ref()?;
        (l.sample_period > 0.0)
            .then(|| l.timing.sample_at(l.sample_period, t))
            .flatten()
    }

    /// Is this agent a sampled sender (publishes samples, not stage estimates)?
    pub fn is_sampled_sender(&self) -> bool {
        self.links.as_ref().is_some_and(|l| l.sample_period > 0.0)
    }

    /// x̂ at the current grid point (after `begin`): the value of a sample taken there.
    pub fn sample_value(&self) -> &[f64] {
        &self.z[self.n..2 * self.n]
    }

    /// Does neighbour `slot` send stage estimates (continuous) rather than samples?
    pub fn exchanges_stages(&self, slot: usize) -> bool {
        self.links
            .as_ref()
            .is_none_or(|l| !l.sampled.get(slot).copied().unwrap_or(false))
    }

    /// The next sample index `push_sample` expects from neighbour `slot`.
    pub fn next_sample(&self, slot: usize) -> u64 {
        self.links.as_ref().map_or(0, |l| l.held.next_sample(slot))
    }

    /// The last sample of neighbour `slot` that must be pushed before `apply_links` at `t`, if
    /// one is still missing: the receiver waits for nothing else.
    pub fn required_sample(&self, slot: usize, t: f64) -> Option<u64> {
        let l = self.links.as_ref()?;
        if !l.sampled.get(slot).copied().unwrap_or(false) {
            return None;
        }
        l.held.required_sample(slot, t)
    }

    /// Sample k of neighbour `slot`, in order from 0 (a dropped one is counted and forgotten).
    pub fn push_sample(&mut self, slot: usize, k: u64, value: &[f64]) -> Result<(), StepError> {
        let agent = self.id + 1;
        let l = self.links.as_mut().ok_or(StepError::Link {
            agent,
            source: LinkError::NotALink {
                sender: 0,
                receiver: agent,
            },
        })?;
        l.held
            .push(slot, k, value)
            .map_err(|source| StepError::Link { agent, source })
    }

    /// Fixes the held values and the activity of every incoming link at grid point `entry`, for
    /// all stages of its step (§10.5); nothing to do for continuous links that always exist.
    pub fn apply_links(&mut self, entry: &ClockEntry) -> Result<(), StepError> {
        let n = self.n;
        let Some(l) = &mut self.links else {
            return Ok(());
        };
        l.held
            .advance_to(entry.t)
            .map_err(|source| StepError::Link {
                agent: self.id + 1,
                source,
            })?;
        for slot in 0..l.held.len() {
            self.weights_now[slot] = if l.held.is_active(slot, entry.t) {
                self.weights[slot]
            } else {
                0.0
            };
            if let Some(held) = l.held.held(slot) {
                let o = slot * self.neighbour_stride;
                self.neighbour_xhat[o..o + n].copy_from_slice(held);
            }
        }
        Ok(())
    }

    /// What this agent received on each incoming link so far (all 0 for continuous links).
    pub fn received_counts(&self) -> Vec<HeldCounts> {
        self.links.as_ref().map_or_else(Vec::new, |l| {
            (0..l.held.len()).map(|s| l.held.counts(s)).collect()
        })
    }

    /// x̂ at the current stage: what the neighbours need.
    pub fn stage_xhat(&self) -> &[f64] {
        &self.stage_state[self.n..2 * self.n]
    }

    /// Neighbour k's stage estimate goes at [k·stride, k·stride + n), in the order of the
    /// configuration: the buffer and the stride.
    pub fn neighbour_xhat_mut(&mut self) -> (&mut [f64], usize) {
        let len = self.neighbour_xhat.len() - CAP;
        (&mut self.neighbour_xhat[..len], self.neighbour_stride)
    }

    /// Neighbour `slot`'s stage estimate is `from`'s current one (in-process).
    #[inline]
    pub fn receive_stage_xhat(&mut self, slot: usize, from: &AgentStepper) {
        let (n, o) = (self.n, slot * self.neighbour_stride);
        if self.neighbour_stride == CAP && from.n == n {
            // One fixed-size copy: the lanes after x̂ (the sender's d) fall into the slot's
            // padding, which the small derivative masks.
            self.neighbour_xhat[o..o + CAP].copy_from_slice(&from.stage_state[n..n + CAP]);
        } else {
            self.neighbour_xhat[o..o + n].copy_from_slice(from.stage_xhat());
        }
    }

    /// The telemetry of the current grid point (valid after stage 0).
    pub fn telemetry(&self) -> &[f64] {
        &self.telemetry
    }

    /// [x, x̂, d, d̂] at the current grid point.
    pub fn state(&self) -> &[f64] {
        &self.z
    }

    /// Evaluates stage `stage` of the grid point's step with the neighbour estimates in place,
    /// and moves to the next stage (or, after the last, to the next grid point's state).
    pub fn evaluate(&mut self, entry: &ClockEntry, stage: usize) -> Result<(), StepError> {
        let stages = self.stages(entry);
        if stage >= stages {
            return Err(StepError::BadStage {
                agent: self.id + 1,
                stage,
                kind: entry.kind,
            });
        }
        let len = self.z.len();
        let gain_index = match (self.scheme, stage) {
            (Scheme::Rk4, 1 | 2) => 1,
            (Scheme::Rk4, 3) => 2,
            _ => 0,
        };
        let (c, g) = (entry.c[gain_index], entry.g[gain_index]);
        let mut slope = std::mem::take(&mut self.slopes);
        let stride = len + CAP;
        self.derivative(c, g, &mut slope[stage * stride..(stage + 1) * stride]);
        if stage == 0 {
            self.fill_telemetry();
            self.check_finite(entry, "telemetry")?;
        }
        let h = entry.h;
        match (entry.kind, self.scheme, stage) {
            (StepKind::Jump | StepKind::Final, _, _) => {}
            (StepKind::Step, Scheme::Euler, _) => {
                for (z, k0) in self.z.iter_mut().zip(&slope[..len]) {
                    *z += h * k0;
                }
            }
            (StepKind::Step, Scheme::Rk4, 0..=2) => {
                let a = if stage == 2 { h } else { 0.5 * h };
                let ks = &slope[stage * stride..stage * stride + len];
                for ((s, z), k) in self.stage_state.iter_mut().zip(&self.z).zip(ks) {
                    *s = z + a * k;
                }
            }
            (StepKind::Step, Scheme::Rk4, _) => {
                let k = |s: usize| &slope[s * stride..s * stride + len];
                let sixth = h / 6.0;
                let ks = k(0).iter().zip(k(1)).zip(k(2)).zip(k(3));
                for (z, (((k0, k1), k2), k3)) in self.z.iter_mut().zip(ks) {
                    *z += sixth * (k0 + 2.0 * k1 + 2.0 * k2 + k3);
                }
            }
        }
        self.slopes = slope;
        if stage + 1 == stages && entry.kind == StepKind::Step {
            self.check_finite(entry, "state")?;
        }
        Ok(())
    }

    /// dz/dt at `stage_state` with gains c, g, written to the first 2n + 2l values of `out`
    /// (2n + 2l + CAP long; the small derivative overwrites the last CAP as well).
    fn derivative(&mut self, c: f64, g: f64, out: &mut [f64]) {
        if let Some(small) = &self.small {
            let inputs = StageInputs {
                state: &self.stage_state,
                neighbours: (&self.neighbour_xhat, self.neighbour_stride),
                weights: &self.weights_now,
                signs: &self.signs,
                active: self.active,
                alpha: self.alpha,
                c,
                g,
            };
            let f = (&self.f, &mut self.scratch.expr[..]);
            small.derivative(f, &inputs, &mut self.small_vectors, out);
        } else {
            let len = self.z.len();
            self.derivative_general(c, g, &mut out[..len]);
        }
    }

    /// [`Self::derivative`] for any n, m, l, into `out` of 2n + 2l values.
    // Indexed loops keep the row-major matrix arithmetic readable and its order fixed.
    #[allow(clippy::needless_range_loop)]
    fn derivative_general(&mut self, c: f64, g: f64, out: &mut [f64]) {
        let (n, m, l) = (self.n, self.m, self.l);
        let s = &self.stage_state[..self.z.len()];
        let (x, rest) = s.split_at(n);
        let (xhat, rest) = rest.split_at(n);
        let (d, dhat) = rest.split_at(l);
        let sc = &mut self.scratch;
        self.f.eval_into(x, &mut sc.fx, &mut sc.expr);
        self.f.eval_into(xhat, &mut sc.fxhat, &mut sc.expr);
        if self.active {
            mat_vec(&self.k, n, l, d, &mut sc.w);
            mat_vec(&self.k, n, l, dhat, &mut sc.what);
        } else {
            sc.w.fill(0.0);
            sc.what.fill(0.0);
        }
        mat_vec(&self.c, m, n, x, &mut sc.y);
        mat_vec(&self.c, m, n, xhat, &mut sc.yhat);
        for p in 0..n {
            let mut consensus = 0.0;
            for (j, (w, s)) in self.weights_now.iter().zip(&self.signs).enumerate() {
                consensus += w * (xhat[p] - s * self.neighbour_xhat[j * self.neighbour_stride + p]);
            }
            sc.u[p] = -self.alpha * c * consensus - sc.what[p];
        }
        let (dx, rest) = out.split_at_mut(n);
        let (dxhat, rest) = rest.split_at_mut(n);
        let (dd, ddhat) = rest.split_at_mut(l);
        for p in 0..n {
            // Cᵀ(y − ŷ), column p of C.
            let mut injection = 0.0;
            for r in 0..m {
                injection += self.c[r * n + p] * (sc.y[r] - sc.yhat[r]);
            }
            dx[p] = sc.fx[p] + sc.u[p] + sc.w[p];
            dxhat[p] = sc.u[p] + sc.fxhat[p] + sc.what[p] + c * injection;
        }
        if self.active {
            for a in 0..l {
                let mut qd = 0.0;
                let mut qdhat = 0.0;
                let mut correction = 0.0;
                for b in 0..l {
                    qd += self.q[a * l + b] * d[b];
                    qdhat += self.q[a * l + b] * dhat[b];
                }
                for p in 0..n {
                    correction += self.k[p * l + a] * (sc.w[p] - sc.what[p]);
                }
                dd[a] = qd;
                ddhat[a] = qdhat + g * correction;
            }
        } else {
            dd.fill(0.0);
            ddhat.fill(0.0);
        }
    }

    fn fill_telemetry(&mut self) {
        let (n, m) = (self.n, self.m);
        let (sc, sv) = (&self.scratch, &self.small_vectors);
        let [y, yhat, u, w, what]: [&[f64]; 5] = if self.small.is_some() {
            [
                &sv.y[..m],
                &sv.yhat[..m],
                &sv.u[..n],
                &sv.w[..n],
                &sv.what[..n],
            ]
        } else {
            [&sc.y, &sc.yhat, &sc.u, &sc.w, &sc.what]
        };
        let t = &mut self.telemetry;
        t[..m].copy_from_slice(y);
        t[m..2 * m].copy_from_slice(yhat);
        let o = 2 * m;
        t[o..o + n].copy_from_slice(&self.stage_state[..n]);
        t[o + n..o + 2 * n].copy_from_slice(&self.stage_state[n..2 * n]);
        t[o + 2 * n..o + 3 * n].copy_from_slice(u);
        t[o + 3 * n..o + 4 * n].copy_from_slice(w);
        t[o + 4 * n..o + 5 * n].copy_from_slice(what);
    }

    /// Whether the state (`what` = "state") or the telemetry is finite; the error names the
    /// first value that is not.
    fn check_finite(&self, entry: &ClockEntry, what: &'static str) -> Result<(), StepError> {
        let state = what == "state";
        let values: &[f64] = if state { &self.z } else { &self.telemetry };
        // One pass without early exit, cheap when everything is fine (the values are few).
        if values.iter().fold(true, |ok, v| ok & v.is_finite()) {
            return Ok(());
        }
        self.non_finite(entry, state, values).map_or(Ok(()), Err)
    }

    /// The error naming the first non-finite value, if there is one.
    #[cold]
    fn non_finite(&self, entry: &ClockEntry, state: bool, values: &[f64]) -> Option<StepError> {
        let (n, l) = (self.n, self.l);
        let telemetry = self.layout().blocks();
        let names: &[(&'static str, usize)] = if state {
            &[("x", n), ("xhat", n), ("d", l), ("dhat", l)]
        } else {
            &telemetry
        };
        let offsets = names.iter().scan(0, |offset, &(quantity, len)| {
            let start = *offset;
            *offset += len;
            Some((quantity, start, len))
        });
        for (quantity, start, len) in offsets {
            let block = &values[start..start + len];
            if let Some(component) = block.iter().position(|v| !v.is_finite()) {
                return Some(StepError::NonFinite {
                    agent: self.id + 1,
                    step: entry.index,
                    t: entry.t,
                    quantity,
                    component: component + 1,
                    value: block[component],
                });
            }
        }
        None
    }
}

/// out = A·v for row-major A (rows×cols).
#[inline]
fn mat_vec(a: &[f64], rows: usize, cols: usize, v: &[f64], out: &mut [f64]) {
    for r in 0..rows {
        let mut acc = 0.0;
        for c in 0..cols {
            acc += a[r * cols + c] * v[c];
        }
        out[r] = acc;
    }
}
