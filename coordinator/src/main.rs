//! `ptbc-coordinator`: loads and validates the scenario, creates the run's services, admits the
//! agent processes and hands each its configuration and its part of the signed graph, publishes
//! the clock (grid points, step sizes, c and g at every stage) a bounded window ahead of the
//! slowest agent, collects every agent's telemetry and writes the result files — the same files
//! `ptbc simulate` writes. It also publishes the live `metrics` stream.
//!
//! Stdout carries a line protocol for `ptbc run`: `ready <run-id>`, then
//! `progress <done> <total> <t>` lines, then `done <status>`.
//! Exit codes: 0 completed, 1 failed, 2 bad input, 128 + signal when interrupted.

mod run_info;

use anyhow::{Context, anyhow};
use clap::Parser;
use ptbc_common::clock::Clock;
use ptbc_common::ipc::{
    self, ClockPublisher, ConfigServer, ControlKind, ControlSubscriber, MetricsPublisher,
    MetricsSample, PeerState, PortCounts, RunId, TelemetrySubscriber, Topology, WaitError,
    WaitStrategy, WakeListener, Waker,
};
use ptbc_common::results::{Execution, ResultWriter, Status};
use ptbc_common::runtime::{self, AgentBootstrap};
use ptbc_common::scenario::DisturbanceOverride;
use ptbc_common::{AgentConfig, Scenario, signals};
use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};

#[derive(Debug, Parser)]
#[command(
    name = "ptbc-coordinator",
    version,
    about = "Coordinator process of a ptbc network (started by `ptbc run`)",
    after_help = "Example:\n  ptbc-coordinator --run-id 0123456789abcdef --agents 10 --out results/run"
)]
struct Args {
    #[arg(long)]
    run_id: String,
    /// Number of agents the launcher starts; must match the scenario.
    #[arg(long)]
    agents: u32,
    /// Scenario file (TOML). Default: the paper's Example 1.
    #[arg(long)]
    scenario: Option<PathBuf>,
    #[arg(long = "disturb", value_name = "AGENT[@ONSET][=d1,d2,...]")]
    disturb: Vec<DisturbanceOverride>,
    #[arg(long)]
    no_disturbance: bool,
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value = "spin-block")]
    wait: String,
    #[arg(long, default_value_t = 200)]
    spin_us: u64,
    /// Grid points the clock runs ahead of the slowest agent.
    #[arg(long, default_value_t = runtime::DEFAULT_WINDOW)]
    window: u32,
    /// Seconds without progress before a live agent counts as hung.
    #[arg(long, default_value_t = runtime::DEFAULT_PROGRESS_TIMEOUT.as_secs_f64())]
    progress_timeout: f64,
    /// Seconds for all agents to connect and report ready.
    #[arg(long, default_value_t = 30.0)]
    startup_timeout: f64,
}

/// Why the run stopped before its end.
#[derive(Debug, thiserror::Error)]
enum Stop {
    #[error("interrupted by signal {0}")]
    Interrupted(i32),
    #[error("{0}")]
    Failed(String),
}

impl From<anyhow::Error> for Stop {
    fn from(e: anyhow::Error) -> Self {
        Stop::Failed(format!("{e:#}"))
    }
}

fn main() -> ExitCode {
    let args = match Args::try_parse() {
        Ok(a) => a,
        Err(e) => {
            let _ = e.print();
            return ExitCode::from(if e.use_stderr() { 2 } else { 0 });
        }
    };
    init_logging();
    signals::install();
    match run(&args) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("ptbc-coordinator: error: {e:#}");
            ExitCode::from(2)
        }
    }
}

fn init_logging() {
    use tracing_subscriber::EnvFilter;
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("warn"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_target(false)
        .try_init();
}

fn say(line: &str) {
    let mut out = std::io::stdout().lock();
    let _ = writeln!(out, "{line}");
    let _ = out.flush();
}

/// Setup errors (bad input, limits) return Err and exit 2; everything after the result files
/// exist ends in a summary with a status.
fn run(args: &Args) -> anyhow::Result<ExitCode> {
    let launched = Instant::now();
    let run: RunId = args.run_id.parse().map_err(|e| anyhow!("--run-id: {e}"))?;
    let strategy = runtime::wait_strategy(&args.wait, args.spin_us).map_err(|e| anyhow!(e))?;
    let scenario =
        runtime::load_scenario(args.scenario.as_deref(), args.no_disturbance, &args.disturb)?;
    if scenario.n_agents() != args.agents as usize {
        anyhow::bail!(
            "--agents {} does not match the scenario's network.agents = {}",
            args.agents,
            scenario.n_agents()
        );
    }
    let clock = Clock::new(&scenario)?;
    let window = args.window.max(2);
    let topo = runtime::topology(&scenario, window)?;
    let need = ipc::estimate_fds(&PortCounts::coordinator(&topo));
    ipc::ensure_fd_limit(need)?;
    let node = ipc::create_node(run, ipc::COORDINATOR_NODE)?;
    let ports = Ports::create(&node, run, &topo, &scenario)
        .context("creating the coordinator's services")?;
    let writer = ResultWriter::create(&args.out, &scenario, &clock)?;
    // Outside readers (examples/python/live_metrics.py) find the run id here while it runs.
    run_info::write(&args.out, run, &scenario, &clock)?;
    say(&format!("ready {run}"));
    tracing::info!(%run, agents = scenario.n_agents(), points = clock.len(), "coordinator ready");

    let mut session = Session {
        args,
        run,
        strategy,
        scenario: &scenario,
        clock: &clock,
        topo: &topo,
        ports,
        writer: Some(writer),
        pids: vec![0; scenario.n_agents()],
        done: 0,
    };
    let start = Instant::now();
    let admitted = session.admit();
    let startup_s = admitted.is_ok().then(|| launched.elapsed().as_secs_f64());
    let phase = Instant::now();
    let outcome = admitted.and_then(|()| session.drive());
    let run_phase_s = startup_s.map(|_| phase.elapsed().as_secs_f64());
    let exchange_rounds: u64 = clock.entries()[..session.done]
        .iter()
        .map(|e| match e.kind {
            ptbc_common::StepKind::Step => scenario.solver.scheme.stages() as u64,
            _ => 1,
        })
        .sum();
    let (status, reason, code) = match &outcome {
        Ok(()) => (Status::Completed, None, ExitCode::SUCCESS),
        Err(Stop::Interrupted(sig)) => (
            Status::Interrupted,
            Some(format!("interrupted by signal {sig}")),
            ExitCode::from((128 + sig).clamp(0, 255) as u8),
        ),
        Err(Stop::Failed(why)) => (Status::Failed, Some(why.clone()), ExitCode::from(1)),
    };
    if outcome.is_err() {
        session.abort_agents();
    }
    let writer = session
        .writer
        .take()
        .ok_or_else(|| anyhow!("result writer missing"))?;
    let summary = writer.finish(
        &scenario,
        &clock,
        status,
        reason.clone(),
        start.elapsed().as_secs_f64(),
        Execution {
            mode: "run".into(),
            agent_pids: session.pids.clone(),
            coordinator_pid: Some(std::process::id()),
            run_id: Some(run.to_string()),
            wait_strategy: Some(format!("{strategy:?}")),
            startup_s,
            run_phase_s,
            exchange_rounds: Some(exchange_rounds),
        },
    )?;
    if let Some(r) = &reason {
        eprintln!("ptbc-coordinator: {r}");
    }
    say(&format!(
        "done {}",
        serde_json::to_string(&summary.status).unwrap_or_default()
    ));
    Ok(code)
}

struct Ports {
    server: ConfigServer,
    control: ControlSubscriber,
    telemetry: Vec<TelemetrySubscriber>,
    clock: ClockPublisher,
    listener: WakeListener,
    agents: Vec<Waker>,
    metrics: MetricsPublisher,
    telemetry_len: usize,
}

impl Ports {
    fn create(
        node: &ipc::Node,
        run: RunId,
        topo: &Topology,
        scenario: &Scenario,
    ) -> anyhow::Result<Self> {
        let n = scenario.n_agents() as u32;
        let telemetry_len = 2 * scenario.m() + 5 * scenario.n();
        Ok(Self {
            server: ConfigServer::create(node, run, n, runtime::EXTRA_READERS)?,
            control: ControlSubscriber::create(node, topo)?,
            telemetry: (0..n)
                .map(|i| TelemetrySubscriber::create(node, topo, i, telemetry_len))
                .collect::<Result<_, _>>()?,
            clock: ClockPublisher::create(node, topo)?,
            listener: WakeListener::for_coordinator(node, topo)?,
            agents: (0..n)
                .map(|i| Waker::to_agent(node, topo, i))
                .collect::<Result<_, _>>()?,
            metrics: MetricsPublisher::create(node, topo)?,
            telemetry_len,
        })
    }
}

struct Session<'a> {
    args: &'a Args,
    run: RunId,
    strategy: WaitStrategy,
    scenario: &'a Scenario,
    clock: &'a Clock,
    topo: &'a Topology,
    ports: Ports,
    writer: Option<ResultWriter>,
    pids: Vec<u32>,
    /// Grid points fully collected.
    done: usize,
}

impl Session<'_> {
    fn check_signal(&self) -> Result<(), Stop> {
        match signals::received() {
            Some(sig) => Err(Stop::Interrupted(sig)),
            None => Ok(()),
        }
    }

    /// Answers config requests and waits until every agent reported ready.
    fn admit(&mut self) -> Result<(), Stop> {
        let n = self.scenario.n_agents();
        let deadline = Instant::now() + Duration::from_secs_f64(self.args.startup_timeout.max(0.1));
        let mut ready = vec![false; n];
        let scenario = self.scenario;
        let topo = self.topo;
        let stall_timeout_ms = (self.args.progress_timeout * 5000.0).max(20_000.0) as u64;
        loop {
            self.check_signal()?;
            let admitted = self
                .ports
                .server
                .poll(|hello| {
                    Ok(AgentBootstrap {
                        config: AgentConfig::from_scenario(scenario, hello.agent as usize),
                        topology: topo.clone(),
                        stall_timeout_ms,
                    })
                })
                .map_err(|e| Stop::Failed(format!("config handshake: {e}")))?;
            for a in admitted {
                tracing::debug!(agent = a.agent + 1, pid = a.pid, "admitted");
                self.pids[a.agent as usize] = a.pid;
            }
            while let Some(msg) = self
                .ports
                .control
                .try_next()
                .map_err(|e| Stop::Failed(format!("control stream: {e}")))?
            {
                let Ok(msg) = msg else { continue };
                let agent = msg.msg.agent as usize;
                match msg.kind {
                    ControlKind::Ready if agent < n => ready[agent] = true,
                    ControlKind::Ready => {}
                    ControlKind::Abort => {
                        return Err(Stop::Failed(format!(
                            "agent {} {} during start-up",
                            agent + 1,
                            runtime::describe_abort_code(msg.msg.code)
                        )));
                    }
                    ControlKind::Stop => {
                        return Err(Stop::Failed(format!(
                            "stop requested by process {} during start-up",
                            msg.msg.pid
                        )));
                    }
                }
            }
            if ready.iter().all(|&r| r) {
                tracing::info!("all {n} agents connected and ready");
                return Ok(());
            }
            if Instant::now() > deadline {
                let missing: Vec<String> = (0..n)
                    .filter(|&i| !ready[i])
                    .map(|i| (i + 1).to_string())
                    .collect();
                return Err(Stop::Failed(format!(
                    "agents {} did not connect and report ready within {} s",
                    missing.join(", "),
                    self.args.startup_timeout
                )));
            }
            // Config requests do not wake the listener; poll them with a bounded sleep.
            std::thread::sleep(Duration::from_micros(300));
        }
    }

    fn publish_ahead(&mut self, next: &mut usize) -> Result<(), Stop> {
        let entries = self.clock.entries();
        let window = self.topo.clock_window() as usize;
        let before = *next;
        while *next < entries.len() && *next < self.done + window {
            self.ports
                .clock
                .publish(&runtime::to_wire(&entries[*next]))
                .map_err(|e| Stop::Failed(format!("publishing the clock: {e}")))?;
            *next += 1;
        }
        if *next > before {
            for w in &self.ports.agents {
                w.wake()
                    .map_err(|e| Stop::Failed(format!("waking agents: {e}")))?;
            }
        }
        Ok(())
    }

    /// The clock and the collection of telemetry, point by point.
    fn drive(&mut self) -> Result<(), Stop> {
        let n = self.scenario.n_agents();
        let len = self.ports.telemetry_len;
        let total = self.clock.len();
        let window = self.topo.clock_window() as usize;
        let progress_timeout = Duration::from_secs_f64(self.args.progress_timeout.max(0.1));
        let mut telemetry = vec![0.0; n * len];
        let mut have = vec![false; n];
        let mut next = 0usize;
        let mut last_progress = Instant::now();
        let mut last_report = Instant::now();
        self.publish_ahead(&mut next)?;
        while self.done < total {
            self.check_signal()?;
            let done = self.done as u64;
            let ports = &mut self.ports;
            let result = self
                .strategy
                .wait(&ports.listener, runtime::WAIT_SLICE, || {
                    while let Some(msg) = ports.control.try_next()? {
                        let Ok(msg) = msg else { continue };
                        if msg.kind == ControlKind::Abort {
                            return Ok(Some(Err((msg.msg.agent, msg.msg.code, msg.msg.step))));
                        }
                    }
                    for (i, sub) in ports.telemetry.iter_mut().enumerate() {
                        if have[i] {
                            continue;
                        }
                        if let Some(h) =
                            sub.try_next_into(&mut telemetry[i * len..(i + 1) * len])?
                        {
                            if h.step != done {
                                return Err(ipc::StreamError::Gap {
                                    service: ipc::service_names::agent_telemetry(i as u32),
                                    expected: done,
                                    got: h.step,
                                });
                            }
                            have[i] = true;
                        }
                    }
                    Ok(have.iter().all(|&h| h).then_some(Ok(())))
                });
            match result {
                Ok(Ok(())) => {
                    let entry = &self.clock.entries()[self.done];
                    let recorded = self.clock.is_recorded(self.done);
                    let writer = self.writer.as_mut().ok_or_else(|| anyhow!("no writer"))?;
                    let row = writer
                        .push(entry, recorded, &telemetry)
                        .map_err(anyhow::Error::from)?;
                    let _ = self.ports.metrics.publish(&MetricsSample {
                        step: entry.index,
                        t: row.t,
                        e_yhat: row.e_yhat,
                        e_y: row.e_y,
                        observer_error: row.observer_error,
                        disturbance_error: row.disturbance_error,
                        control_max: row.control_max,
                    });
                    have.fill(false);
                    self.done += 1;
                    last_progress = Instant::now();
                    if next - self.done <= window / 2 {
                        self.publish_ahead(&mut next)?;
                    }
                    if last_report.elapsed() >= Duration::from_millis(100) || self.done == total {
                        last_report = Instant::now();
                        say(&format!("progress {} {total} {}", self.done, row.t));
                    }
                }
                Ok(Err((agent, code, step))) => {
                    let t = self
                        .clock
                        .entries()
                        .get(step as usize)
                        .map_or(f64::NAN, |e| e.t);
                    return Err(Stop::Failed(format!(
                        "agent {} {} at grid point {step} (t = {t}); the run stopped there",
                        agent + 1,
                        runtime::describe_abort_code(code)
                    )));
                }
                Err(WaitError::Condition(e)) => {
                    return Err(Stop::Failed(format!("telemetry: {e}")));
                }
                Err(WaitError::Wake(e)) => return Err(Stop::Failed(format!("wake-up: {e}"))),
                Err(WaitError::Timeout { .. }) => {
                    self.check_peers(&have, last_progress.elapsed(), progress_timeout)?;
                }
            }
        }
        Ok(())
    }

    /// After a quiet slice: a dead agent fails the run at once, a live one that has not
    /// reported for `progress_timeout` counts as hung.
    fn check_peers(
        &self,
        have: &[bool],
        quiet: Duration,
        progress_timeout: Duration,
    ) -> Result<(), Stop> {
        let entry = &self.clock.entries()[self.done];
        let nodes = ipc::list_nodes(self.run).map_err(|e| Stop::Failed(format!("{e}")))?;
        let missing: Vec<usize> = (0..have.len()).filter(|&i| !have[i]).collect();
        for &i in &missing {
            let name = ipc::agent_node_name(i as u32);
            let state = nodes.iter().find(|n| n.name == name).map(|n| n.state);
            let gone = match state {
                Some(PeerState::Dead) => Some("died"),
                None if quiet > Duration::from_secs(1) => Some("left the run"),
                _ => None,
            };
            if let Some(how) = gone {
                return Err(Stop::Failed(format!(
                    "agent {} (pid {}) {how} at grid point {} (t = {}); the run stopped there",
                    i + 1,
                    self.pids[i],
                    entry.index,
                    entry.t
                )));
            }
        }
        if quiet > progress_timeout {
            let ids: Vec<String> = missing.iter().map(|i| (i + 1).to_string()).collect();
            return Err(Stop::Failed(format!(
                "no progress for {:.1} s at grid point {} (t = {}): agent(s) {} are alive but have not reported (stopped or hung?)",
                quiet.as_secs_f64(),
                entry.index,
                entry.t,
                ids.join(", ")
            )));
        }
        Ok(())
    }

    /// Tells every agent to stop: an abort entry on the clock, and a wake-up.
    fn abort_agents(&mut self) {
        let abort = ipc::ClockEntry {
            kind: ipc::ClockKind::Abort as u32,
            ..Default::default()
        };
        let _ = self.ports.clock.publish(&abort);
        for w in &self.ports.agents {
            let _ = w.wake();
        }
    }
}
