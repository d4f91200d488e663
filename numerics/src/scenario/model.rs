//! The validated scenario: the types the rest of the system computes with, every value checked.

use super::file::{AfterT, ProtocolKind, ScenarioFile, Scheme};
use crate::expr::Dynamics;
use crate::graph::SignedGraph;
use crate::links::LinkModel;
use crate::spectra::Spectra;
use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};

/// Gains and timing of the protocol.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Protocol {
    /// Prescribed-time or asymptotic.
    pub kind: ProtocolKind,
    /// The prescribed time T.
    pub t_prescribed: f64,
    /// The start time t0.
    pub t0: f64,
    /// The exponent of μ(t), > 2.
    pub h: f64,
    /// The constant part of c(t), > 0.
    pub k1: f64,
    /// The weight of μ̇/μ in c(t), ≥ 0.
    pub k2: f64,
    /// The consensus gain, > 0.
    pub alpha: f64,
    /// After t0 + T: hold c = k1, or repeat the window (prescribed protocol only).
    #[serde(default)]
    pub after_t: AfterT,
}

impl Protocol {
    /// t0 + T, where μ becomes singular.
    pub fn t_star(&self) -> f64 {
        self.t0 + self.t_prescribed
    }

    /// Does a new prescribed-time window start at every t0 + kT?
    pub fn repeats(&self) -> bool {
        self.kind == ProtocolKind::Prescribed && self.after_t == AfterT::Repeat
    }

    /// t0 + kT, the end of window k (from 1) and the start of window k + 1 (k = 0: t0 itself):
    /// one multiplication and one addition, never a sum of windows.
    pub fn window_end(&self, k: u64) -> f64 {
        if k == 0 {
            return self.t0;
        }
        self.t0 + k as f64 * self.t_prescribed
    }

    /// The interval (t0 + kT − ε, t0 + kT) the clock carries the state across without
    /// integrating it, if `t` lies in one up to `t_end`: with `hold_k1` only the one before T,
    /// with `repeat` the one before every window end.
    pub fn skipped_gap(&self, t: f64, eps: f64) -> Option<(f64, f64)> {
        if self.kind != ProtocolKind::Prescribed {
            return None;
        }
        let k = if self.repeats() {
            ((t - self.t0) / self.t_prescribed).ceil().max(1.0) as u64
        } else {
            1
        };
        // The window end just above t, and the one below in case of rounding in the division.
        [k, k.saturating_sub(1).max(1), k + 1]
            .into_iter()
            .filter(|&k| k == 1 || self.repeats())
            .map(|k| self.window_end(k))
            .find(|&end| t > end - eps && t < end)
            .map(|end| (end - eps, end))
    }
}

/// Solver settings, validated (see [`super::SolverSection`] for their meaning).
#[derive(Debug, Clone, PartialEq)]
pub struct Solver {
    /// The integration scheme.
    pub scheme: Scheme,
    /// The pre-T stage ends at τ = tau_max.
    pub tau_max: f64,
    /// Multiplies every step before T (and every step of a protocol without a segment after
    /// T): the given `solver.step_scale`, or the one chosen to meet the tolerance
    /// (`crate::step_control`), or 1 before that choice is made.
    pub step_scale: f64,
    /// Multiplies every step after T (prescribed protocol, `after_T = "hold_k1"`): the given
    /// `solver.post_T_step_scale`, else `step_scale` as given, or the one chosen for the
    /// segment after T.
    pub post_t_step_scale: f64,
    /// `solver.tolerance`.
    pub tolerance: f64,
    /// Where `step_scale` comes from.
    pub step_choice: StepChoice,
    /// Why the choice of `step_scale` stopped before the tolerance was met, if it did.
    pub step_stop: Option<StepStop>,
    /// |λ·dt| of the stiffest mode as a fraction of the stability limit.
    pub stability_fraction: f64,
    /// The same fraction at t0 and at each disturbance onset.
    pub start_fraction: f64,
    /// Fixed step in τ before T, if given.
    pub dtau: Option<f64>,
    /// Fixed step in t after T (and for the asymptotic protocol), if given.
    pub dt: Option<f64>,
    /// End of the run.
    pub t_end: f64,
    /// Interval of the recorded grid points.
    pub record_interval: f64,
    /// Sorted, without duplicates, inside (t0, t_end].
    pub checkpoints: Vec<f64>,
    /// Step budget.
    pub max_steps: u64,
}

/// Where a run's step scale comes from (summary.json `step_control.source`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "source")]
pub enum StepChoice {
    /// `solver.step_scale` was given: used as it is, the tolerance not.
    Given,
    /// Not chosen yet: the scenario as read, before `crate::step_control::choose` (library
    /// use; every `ptbc` command chooses).
    Unchosen,
    /// Chosen by `crate::step_control::choose` after `tries` estimating passes.
    Chosen {
        /// Passes made (1: the first scale met the tolerance or no smaller one was tried).
        tries: u32,
    },
}

/// Why `crate::step_control::choose` stopped on a scale whose estimate is still above the
/// tolerance (summary.json `step_control.reason`): smaller steps would not help, or would cost
/// too much.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StepStop {
    /// The last shrink of the scale by `shrink` lowered the estimate by the factor `fell`, far
    /// less than the `predicted` factor of the scheme's order: the estimate is not in the
    /// asymptotic range (round-off or a feature the grid does not resolve), so further
    /// shrinking is not trusted. The finer try is kept.
    NotAsymptotic {
        /// New scale / old scale.
        shrink: f64,
        /// Old estimate / new estimate.
        fell: f64,
        /// (old scale / new scale)^p.
        predicted: f64,
    },
    /// The next try, at `scale`, would take about `steps` steps: beyond `budget`, 16× the
    /// first try's steps of the segment whose scale it is (or of the whole grid, at most
    /// `solver.max_steps`).
    Budget {
        /// The scale the rule asked for.
        scale: f64,
        /// Its steps, about.
        steps: u64,
        /// The budget.
        budget: u64,
    },
    /// Every try was made (`crate::step_control::MAX_TRIES`).
    Tries,
}

impl std::fmt::Display for StepStop {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match *self {
            Self::NotAsymptotic {
                shrink,
                fell,
                predicted,
            } => write!(
                f,
                "the estimate fell only {fell:.3}× when the steps shrank {shrink:.3}× (the \
                 scheme's order predicts {predicted:.3}×): it is not in the scheme's asymptotic \
                 range, so smaller steps were not tried; the finer try is kept"
            ),
            Self::Budget {
                scale,
                steps,
                budget,
            } => write!(
                f,
                "the next try (step_scale {scale:.4}) would take about {steps} steps, beyond the \
                 budget of {budget} (16× the first try's steps of the segment, or of the whole \
                 grid, at most solver.max_steps); the last try is kept"
            ),
            Self::Tries => write!(
                f,
                "every try was made and the estimate is still above the tolerance; the last \
                 try is kept"
            ),
        }
    }
}

/// ε = T·e^{−τ_max}: the pre-T stage ends at t0 + T − ε.
pub fn pre_t_gap(protocol: &Protocol, solver: &Solver) -> f64 {
    protocol.t_prescribed * (-solver.tau_max).exp()
}

/// One agent's initial values and disturbance.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AgentSetup {
    /// x_i(t0).
    pub x0: Vec<f64>,
    /// x̂_i(t0).
    pub xhat0: Vec<f64>,
    /// Exosystem state at the onset.
    pub d0: Vec<f64>,
    /// d̂_i(t0).
    pub dhat0: Vec<f64>,
    /// `None`: σ_i = 0 for the whole run. `Some(t)`: σ_i = 1 from t on.
    pub onset: Option<f64>,
}

/// A scenario that passed validation.
#[derive(Debug, Clone)]
pub struct Scenario {
    /// The scenario's name.
    pub name: String,
    /// Its free-text description.
    pub description: String,
    /// The signed graph with its grouping.
    pub graph: SignedGraph,
    /// f, compiled.
    pub dynamics: Dynamics,
    /// Per agent, its own f (`dynamics.agents`), or `None` for `dynamics` (docs/model.md §11.2).
    pub agent_dynamics: Vec<Option<Dynamics>>,
    /// The links between the agents (docs/model.md §10): continuous and always there unless
    /// `[links]` says otherwise.
    pub links: LinkModel,
    /// m×n output matrix.
    pub c: DMatrix<f64>,
    /// l×l exosystem matrix.
    pub q: DMatrix<f64>,
    /// n×l disturbance matrix.
    pub k: DMatrix<f64>,
    /// Gains and timing.
    pub protocol: Protocol,
    /// Every agent's initial values and disturbance, in agent order.
    pub agents: Vec<AgentSetup>,
    /// Solver settings.
    pub solver: Solver,
    /// Spectra, g0 and ρ.
    pub spectra: Spectra,
    /// The file as given, with every drawn initial value made explicit: re-running it reproduces
    /// the run bit for bit.
    pub resolved: ScenarioFile,
}

impl Scenario {
    /// N, the number of agents.
    pub fn n_agents(&self) -> usize {
        self.graph.len()
    }
    /// n, the state dimension.
    pub fn n(&self) -> usize {
        self.c.ncols()
    }
    /// m, the output dimension.
    pub fn m(&self) -> usize {
        self.c.nrows()
    }
    /// l, the exosystem dimension.
    pub fn l(&self) -> usize {
        self.q.nrows()
    }

    /// The f agent `i` (0-based) runs.
    pub fn dynamics_of(&self, i: usize) -> &Dynamics {
        self.agent_dynamics
            .get(i)
            .and_then(Option::as_ref)
            .unwrap_or(&self.dynamics)
    }

    /// Does the run differ from the continuous protocol of §§1–9 (sampled or switching links,
    /// or agents with their own f)? Then it reports links.csv and link settings.
    pub fn has_links(&self) -> bool {
        !self.links.is_continuous() || self.agent_dynamics.iter().any(Option::is_some)
    }

    /// Is σ_i = 1 at any time for any agent?
    pub fn any_disturbance(&self) -> bool {
        self.agents.iter().any(|a| a.onset.is_some())
    }

    /// The same scenario on the steps of `scale` in every segment, which `choice` says where
    /// from (see [`Self::with_step_scales`]).
    pub fn with_step_scale(&self, scale: f64, choice: StepChoice) -> Self {
        self.with_step_scales([scale, scale], choice)
    }

    /// The same scenario on the steps of `pre_t` before T and `post_t` after it, which
    /// `choice` says where from. The resolved file states the scales (`post_T_step_scale` only
    /// when it differs), so re-running it reproduces the run's grid.
    pub fn with_step_scales(&self, [pre_t, post_t]: [f64; 2], choice: StepChoice) -> Self {
        let mut s = self.clone();
        s.solver.step_scale = pre_t;
        s.solver.post_t_step_scale = post_t;
        s.solver.step_choice = choice;
        s.solver.step_stop = None;
        if choice != StepChoice::Unchosen {
            s.resolved.solver.step_scale = Some(pre_t);
            s.resolved.solver.post_t_step_scale = (post_t != pre_t).then_some(post_t);
        }
        s
    }

    /// The resolved scenario as TOML (explicit initial values at full precision).
    pub fn resolved_toml(&self) -> String {
        toml::to_string(&self.resolved).unwrap_or_else(|e| format!("# not serialisable: {e}\n"))
    }
}
