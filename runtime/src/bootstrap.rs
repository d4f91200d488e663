//! What the coordinator and the agent processes agree on beyond the wire types of [`crate::ipc`]:
//! the bootstrap an agent receives, the resolved scenario `ptbc run` hands its coordinator,
//! clock-entry conversion, the abort codes that name a failing quantity, and default timeouts.

use crate::ipc::{self, Topology};
use ptbc_numerics::agent::{AgentConfig, StepError};
use ptbc_numerics::clock::{Clock, ClockCount, ClockEntry, ClockError, StepKind};
use ptbc_numerics::scenario::{
    DisturbanceOverride, Scenario, ScenarioError, ScenarioFile, StepChoice, StepStop,
    apply_disturbance_overrides, read_file,
};
use ptbc_numerics::spectra::Spectra;
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::time::Duration;

/// Spare reader/client slots on every service for outside tools (iox2, Python, viewers).
pub const EXTRA_READERS: u32 = 1;

/// Default clock window: how many grid points the coordinator publishes ahead of the slowest
/// agent's telemetry.
pub const DEFAULT_WINDOW: u32 = 16;

/// A peer that makes no progress for this long is reported as hung (SIGSTOP, deadlock, …).
pub const DEFAULT_PROGRESS_TIMEOUT: Duration = Duration::from_secs(4);

/// How long the coordinator's set-up, and then the agents' connection, may take.
pub const DEFAULT_STARTUP_TIMEOUT: Duration = Duration::from_secs(60);

/// Waits are cut in slices this long so liveness, signals and deadlines are checked.
pub const WAIT_SLICE: Duration = Duration::from_millis(100);

/// What the coordinator hands agent i in the config handshake.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct AgentBootstrap {
    pub config: AgentConfig,
    pub topology: Topology,
    /// Agents give up when nothing moves for this long and the coordinator still looks alive.
    pub stall_timeout_ms: u64,
    /// The coordinator's process, so agents check its liveness in `/proc` (one small read)
    /// instead of listing the run's nodes (which reads every node's files, N agents at once).
    pub coordinator_pid: u32,
}

impl AgentBootstrap {
    /// Agent `agent`'s bootstrap (0-based), made by the coordinator: `coordinator_pid` is the
    /// calling process.
    pub fn for_agent(
        scenario: &Scenario,
        topology: &Topology,
        agent: usize,
        stall_timeout_ms: u64,
    ) -> Self {
        Self {
            config: AgentConfig::from_scenario(scenario, agent),
            topology: topology.clone(),
            stall_timeout_ms,
            coordinator_pid: std::process::id(),
        }
    }
}

/// The scenario as `ptbc run` resolved and validated it (overrides applied, every initial
/// value written out, spectra computed), handed to its coordinator on stdin: the coordinator
/// holds exactly the launcher's scenario, however the file changes meanwhile, and does not
/// estimate the spectra again.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ResolvedScenario {
    /// [`Scenario::resolved_toml`].
    pub toml: String,
    pub spectra: Spectra,
    /// What the launcher's walk over the clock's grid found: the coordinator builds the same
    /// clock without walking it again.
    pub clock: ClockCount,
    /// With the step scale (stated in `toml`) chosen by the launcher to meet `solver.tolerance`
    /// (`ptbc_numerics::step_control`): the tries it took; `None` when it was given. (Not the
    /// tagged [`StepChoice`] itself: bincode does not decode internally tagged enums.)
    pub step_tries: Option<u32>,
    /// Why the launcher's choice stopped above the tolerance, if it did (summary.json
    /// `step_control.reason`).
    pub step_stop: Option<StepStop>,
}

/// A [`ResolvedScenario`] that cannot be read back.
#[derive(Debug, thiserror::Error)]
pub enum HandOverError {
    #[error("encoding the resolved scenario")]
    Encode(#[from] bincode::error::EncodeError),
    #[error("decoding the resolved scenario")]
    Decode(#[from] bincode::error::DecodeError),
    #[error("the resolved scenario has {0} trailing bytes")]
    Trailing(usize),
    #[error(transparent)]
    Scenario(#[from] ScenarioError),
    #[error("the clock of the resolved scenario: {0}")]
    Clock(#[from] ClockError),
}

impl ResolvedScenario {
    /// Where the coordinator's messages say the scenario came from.
    pub const ORIGIN: &str = "<the scenario resolved by ptbc run>";

    pub fn of(scenario: &Scenario, clock: &Clock) -> Self {
        Self {
            toml: scenario.resolved_toml(),
            spectra: scenario.spectra.clone(),
            clock: clock.count(),
            step_tries: match scenario.solver.step_choice {
                StepChoice::Chosen { tries } => Some(tries),
                StepChoice::Given | StepChoice::Unchosen => None,
            },
            step_stop: scenario.solver.step_stop,
        }
    }

    pub fn encode(&self) -> Result<Vec<u8>, HandOverError> {
        Ok(bincode::serde::encode_to_vec(
            self,
            bincode::config::standard(),
        )?)
    }

    pub fn decode(bytes: &[u8]) -> Result<Self, HandOverError> {
        let (me, used) =
            bincode::serde::decode_from_slice::<Self, _>(bytes, bincode::config::standard())?;
        match bytes.len() - used {
            0 => Ok(me),
            n => Err(HandOverError::Trailing(n)),
        }
    }

    /// The scenario again, without re-drawing or re-estimating anything, and its clock without
    /// walking the grid again.
    pub fn scenario_and_clock(self) -> Result<(Scenario, Clock), HandOverError> {
        let scenario = Scenario::from_resolved_toml(&self.toml, Self::ORIGIN, self.spectra)?;
        let mut scenario = match self.step_tries {
            Some(tries) => {
                let scales = [
                    scenario.solver.step_scale,
                    scenario.solver.post_t_step_scale,
                ];
                scenario.with_step_scales(scales, StepChoice::Chosen { tries })
            }
            None => scenario,
        };
        scenario.solver.step_stop = self.step_stop;
        let clock = Clock::with_count(&scenario, self.clock)?;
        Ok((scenario, clock))
    }
}

/// Loads a scenario with the command line's disturbance overrides: `ptbc run` and
/// `ptbc simulate` do it once, as does a coordinator started by hand.
pub fn load_scenario(
    path: Option<&Path>,
    no_disturbance: bool,
    overrides: &[DisturbanceOverride],
) -> Result<Scenario, ScenarioError> {
    let (file, origin) = read_scenario(path, no_disturbance, overrides)?;
    validate_scenario(file, origin)
}

/// First half of [`load_scenario`]: the parsed file with the overrides applied, not yet
/// validated (validation computes O(N³) spectra; check cheap limits on the file first).
pub fn read_scenario(
    path: Option<&Path>,
    no_disturbance: bool,
    overrides: &[DisturbanceOverride],
) -> Result<(ScenarioFile, String), ScenarioError> {
    let (mut file, origin) = read_file(path)?;
    apply_disturbance_overrides(&mut file, no_disturbance, overrides);
    Ok((file, origin))
}

/// Second half of [`load_scenario`].
pub fn validate_scenario(file: ScenarioFile, origin: String) -> Result<Scenario, ScenarioError> {
    Scenario::from_file(file).map_err(|kind| ScenarioError { origin, kind })
}

/// What this machine must allow for a process network of `n_agents` agents: the transport's
/// own cap, the coordinator's file descriptors (the soft limit is raised up to the hard limit
/// on the way, and children inherit it), and room for N + 2 processes. Depends on N only, so
/// it runs before the scenario is validated. The error names every limit that is too low and
/// how to raise it.
pub fn check_network_limits(n_agents: usize) -> Result<ipc::FdLimit, String> {
    let mut problems = Vec::new();
    if n_agents > Topology::MAX_AGENTS {
        problems.push(format!(
            "the iceoryx2 transport of this build supports at most {} agents per run (its \
             service limits grow with N; the cap is compiled in, see Topology::MAX_AGENTS)",
            Topology::MAX_AGENTS
        ));
    }
    let need = ipc::estimate_fds(&ipc::PortCounts::coordinator_for(
        n_agents,
        EXTRA_READERS as usize,
    ));
    let fds = match ipc::ensure_fd_limit(need) {
        Ok(l) => Some(l),
        Err(e) => {
            let nr_open = std::fs::read_to_string("/proc/sys/fs/nr_open")
                .ok()
                .and_then(|t| t.trim().parse::<u64>().ok())
                .filter(|&cap| cap < need)
                .map_or_else(String::new, |cap| {
                    format!(
                        "; no RLIMIT_NOFILE can exceed the kernel's fs.nr_open = {cap}: raise that \
                         first (`sysctl -w fs.nr_open={}` as root)",
                        need.next_power_of_two()
                    )
                });
            problems.push(format!(
                "file descriptors (RLIMIT_NOFILE) for the coordinator of {n_agents} agents: \
                 {e}{nr_open}"
            ));
            None
        }
    };
    let procs = n_agents as u64 + 2;
    let nproc = rustix::process::getrlimit(rustix::process::Resource::Nproc);
    if let Some(limit) = nproc.current
        && procs > limit
    {
        problems.push(format!(
            "processes (RLIMIT_NPROC): the run needs {procs} processes but the limit is {limit}; \
             raise it with `ulimit -u {procs}` (hard limit: /etc/security/limits.conf `nproc`)"
        ));
    }
    for (key, file) in [
        ("kernel.pid_max", "/proc/sys/kernel/pid_max"),
        ("kernel.threads-max", "/proc/sys/kernel/threads-max"),
    ] {
        let Some(max) = std::fs::read_to_string(file)
            .ok()
            .and_then(|t| t.trim().parse::<u64>().ok())
        else {
            continue;
        };
        let in_use = std::fs::read_dir("/proc").map_or(0, |rd| {
            rd.flatten()
                .filter(|e| {
                    e.file_name()
                        .to_string_lossy()
                        .bytes()
                        .all(|b| b.is_ascii_digit())
                })
                .count() as u64
        });
        if procs + in_use > max {
            problems.push(format!(
                "processes ({key}): the run needs {procs} more processes, {in_use} exist and the \
                 kernel allows {max}; raise it with `sysctl -w {key}={}` (as root)",
                (procs + in_use).next_power_of_two()
            ));
        }
    }
    match (problems.is_empty(), fds) {
        (true, Some(l)) => Ok(l),
        _ => Err(format!(
            "{n_agents} agents do not fit this machine's limits for a process network: {}{}",
            problems.join("; "),
            if n_agents <= ptbc_numerics::scenario::MAX_AGENTS {
                " (`ptbc simulate` runs the same scenario in one process)"
            } else {
                ""
            }
        )),
    }
}

/// The communication topology of a scenario: agent i reads exactly its graph neighbours.
pub fn topology(scenario: &Scenario, window: u32) -> Result<Topology, ipc::TopologyError> {
    let neighbours = (0..scenario.n_agents())
        .map(|i| {
            scenario
                .graph
                .neighbours(i)
                .iter()
                .map(|nb| nb.agent as u32)
                .collect()
        })
        .collect();
    let topo = Topology::new(neighbours, window)?.with_extra_readers(EXTRA_READERS);
    // With sampled links agents leave lock-step: a receiver may run ahead of a sender by the
    // link's delay, and so may a continuous sender ahead of a reader that waits for it while
    // it waits for nobody. An agent is never more than the clock window ahead of the slowest,
    // so a reader's buffer holds every estimate (one per stage) of window + 1 grid points: none
    // is ever overwritten, which the reader would see as a gap in the sequence, an error.
    let stages = scenario.solver.scheme.stages() as u32;
    let buffer = stages
        .saturating_mul(window.saturating_add(1))
        .saturating_add(1)
        .max(4);
    Ok(
        if scenario.links.sample_periods().iter().any(|&ts| ts > 0.0) {
            topo.with_xhat_buffer(buffer)
        } else {
            topo
        },
    )
}

pub fn to_wire(e: &ClockEntry) -> ipc::ClockSample {
    ipc::ClockSample {
        step: e.index,
        kind: e.kind as u32,
        _reserved: 0,
        t: e.t,
        h: e.h,
        c: e.c,
        g: e.g,
    }
}

/// `None` for an abort entry; `Err` for a kind this build does not know.
pub fn from_wire(w: &ipc::ClockSample) -> Result<Option<ClockEntry>, u32> {
    if w.kind == ipc::ClockKind::Abort as u32 {
        return Ok(None);
    }
    let kind = StepKind::from_u32(w.kind).ok_or(w.kind)?;
    Ok(Some(ClockEntry {
        index: w.step,
        kind,
        t: w.t,
        h: w.h,
        c: w.c,
        g: w.g,
    }))
}

/// Quantities an abort code can name.
const QUANTITIES: [&str; 11] = [
    "x",
    "xhat",
    "d",
    "dhat",
    "y",
    "yhat",
    "u",
    "w",
    "what",
    "telemetry",
    "state",
];

/// Abort codes: 0 unspecified, 1 interrupted, 2 transport failure, 3 protocol violation,
/// 4 configuration; for a non-finite value of quantity q (index into the quantity list) at
/// 1-based component c: 100000·v + 1000·(q + 1) + c, with v = 1 NaN, 2 +inf, 3 −inf.
pub mod abort_code {
    pub const UNSPECIFIED: u32 = 0;
    pub const INTERRUPTED: u32 = 1;
    pub const TRANSPORT: u32 = 2;
    pub const PROTOCOL: u32 = 3;
    pub const CONFIG: u32 = 4;
}

pub fn step_error_code(e: &StepError) -> u32 {
    match e {
        StepError::NonFinite {
            quantity,
            component,
            value,
            ..
        } => {
            let q = QUANTITIES.iter().position(|n| n == quantity).unwrap_or(9) as u32;
            let v = if value.is_nan() {
                1
            } else if *value > 0.0 {
                2
            } else {
                3
            };
            100_000 * v + 1000 * (q + 1) + (*component as u32).min(999)
        }
        StepError::BadStage { .. } | StepError::Link { .. } => abort_code::PROTOCOL,
    }
}

/// A person's reading of an abort code.
pub fn describe_abort_code(code: u32) -> String {
    match code {
        abort_code::UNSPECIFIED => "gave up (see its log)".into(),
        abort_code::INTERRUPTED => "was interrupted by a signal".into(),
        abort_code::TRANSPORT => "lost its iceoryx2 transport (see its log)".into(),
        abort_code::PROTOCOL => "saw a protocol violation (see its log)".into(),
        abort_code::CONFIG => "could not use its configuration (see its log)".into(),
        c if c >= 1000 => {
            let (v, rest) = (c / 100_000, c % 100_000);
            let q = (rest / 1000)
                .checked_sub(1)
                .and_then(|i| QUANTITIES.get(i as usize))
                .unwrap_or(&"a value");
            let value = match v {
                1 => " (NaN)",
                2 => " (+inf)",
                3 => " (-inf)",
                _ => "",
            };
            format!("computed a non-finite {q}[{}]{value}", rest % 1000)
        }
        c => format!("aborted with code {c}"),
    }
}

/// Writes one line to stderr in a single `write`, so that the lines of processes sharing one
/// pipe (the agents of a run all inherit the launcher's stderr) never interleave mid-line;
/// pipes keep writes of up to 4096 bytes whole. `eprintln!` writes piece by piece.
pub fn eprint_line(line: &str) {
    use std::io::Write;
    let mut buf = String::with_capacity(line.len() + 1);
    buf.push_str(line);
    buf.push('\n');
    let _ = std::io::stderr().lock().write_all(buf.as_bytes());
}

/// Logging of every ptbc binary: `tracing` to stderr, `RUST_LOG` if set, else `default` (e.g.
/// `"warn"`), in colour only when stderr is a terminal and `NO_COLOR` is unset or empty
/// (no-color.org), so a log file or a pipe never holds escape codes. Also sets iceoryx2's own
/// logger from the same variables (see [`crate::ipc::init_iceoryx2_logging`]).
pub fn init_logging(default: &str) {
    use std::io::IsTerminal;
    use tracing_subscriber::EnvFilter;
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new(default));
    let colour = std::io::stderr().is_terminal()
        && std::env::var_os("NO_COLOR").is_none_or(|v| v.is_empty());
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(colour)
        .with_target(false)
        .try_init();
    ipc::init_iceoryx2_logging();
}

/// The start of the agent and coordinator binaries: their command line parsed (on a bad one,
/// clap's message and exit code 2; `--help` exits 0), then logging ([`init_logging`] at `warn`)
/// and the signal flag ([`crate::signals::install`]). `Err` is the exit code to return at once.
pub fn start_process<A: clap::Parser>() -> Result<A, std::process::ExitCode> {
    let args = A::try_parse().map_err(|e| {
        let _ = e.print();
        std::process::ExitCode::from(if e.use_stderr() { 2 } else { 0 })
    })?;
    init_logging("warn");
    crate::signals::install();
    Ok(args)
}

/// `--pace` of `ptbc run` and the coordinator: a finite number > 0 of simulated seconds per
/// wall second.
pub fn parse_pace(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(x) if x.is_finite() && x > 0.0 => Ok(x),
        _ => Err(format!(
            "{s}: must be a finite number > 0 (simulated seconds per wall second)"
        )),
    }
}

/// Outside readers `metrics` has room for: one slot beyond the run's own spare reader for
/// tools ([`EXTRA_READERS`]), as `Topology::metrics_limits` sets it.
pub const METRICS_READER_SLOTS: u32 = 1 + EXTRA_READERS;

/// `--wait-for-readers` of `ptbc run` and the coordinator: 0 (the default: the run waits for
/// no one) up to the reader slots `metrics` has.
pub fn parse_wait_for_readers(s: &str) -> Result<u32, String> {
    match s.parse::<u32>() {
        Ok(k) if k <= METRICS_READER_SLOTS => Ok(k),
        Ok(_) => Err(format!(
            "{s}: at most {METRICS_READER_SLOTS} (the reader slots of `metrics`)"
        )),
        Err(_) => Err(format!(
            "{s}: must be a whole number >= 0 (readers of `metrics`)"
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resolved_scenario_round_trips() {
        // Scales chosen for the tolerance (one a segment) come back as chosen, with its tries.
        let mut s = Scenario::paper_example()
            .unwrap()
            .with_step_scales([0.75, 0.5], StepChoice::Chosen { tries: 2 });
        s.solver.step_stop = Some(StepStop::NotAsymptotic {
            shrink: 0.75,
            fell: 1.5,
            predicted: 3.16,
        });
        let clock = Clock::new(&s).unwrap();
        let bytes = ResolvedScenario::of(&s, &clock).encode().unwrap();
        let (again, clock_again) = ResolvedScenario::decode(&bytes)
            .unwrap()
            .scenario_and_clock()
            .unwrap();
        assert_eq!(again.resolved_toml(), s.resolved_toml());
        assert_eq!(again.agents, s.agents);
        assert_eq!(again.solver, s.solver);
        // The clock handed over is the one a walk of the scenario finds, point for point.
        assert_eq!(clock_again.count(), Clock::new(&again).unwrap().count());
        assert!(clock_again.cursor().eq(clock.cursor()));
        let mut longer = bytes.clone();
        longer.push(0);
        assert!(matches!(
            ResolvedScenario::decode(&longer),
            Err(HandOverError::Trailing(1))
        ));
        assert!(matches!(
            ResolvedScenario::decode(&bytes[..bytes.len() / 2]),
            Err(HandOverError::Decode(_))
        ));
    }
}
