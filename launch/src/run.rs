//! `ptbc run`: starts the coordinator and one process per agent, supervises them, forwards
//! Ctrl-C / SIGTERM, and makes sure no process and no iceoryx2 resource of the run outlives it.
//!
//! The scenario is read and validated here, once: the coordinator gets it resolved (every
//! initial value written out) with its spectra on stdin ([`ResolvedScenario`]), so a file
//! changed meanwhile changes nothing. In order: [`spawn`] the coordinator, [`supervise`] it
//! until it is ready, spawn the agents, supervise the run to the coordinator's end, end the
//! agents ([`ending`]) and report ([`outcome`]).

mod clean;
mod ending;
mod outcome;
mod spawn;
mod supervise;

pub use clean::{CleanArgs, clean};
pub use spawn::sibling;

use crate::args::{NetArgs, Results, prepare_out_dir};
use crate::error::BadInput;
use anyhow::{Context, Result};
use ptbc_numerics::{Clock, Scenario};
use ptbc_runtime::bootstrap::{self, ResolvedScenario};
use ptbc_runtime::hosts::Placement;
use ptbc_runtime::ipc::{self, RunId};
use spawn::Executables;
use std::io::IsTerminal;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;
use supervise::{Phase, Supervisor};

pub fn run(net: NetArgs, quiet: bool) -> Result<ExitCode> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("starting the supervisor runtime")?;
    rt.block_on(run_async(net, quiet))
}

/// The run, decided before anything is spawned.
struct Prepared {
    scenario: Scenario,
    clock: Clock,
    out: PathBuf,
    exes: Executables,
    /// With `--hosts`: the placement and `ptbc-host`, whose `link` stands in for the remote agents.
    hosts: Option<(Placement, PathBuf)>,
}

/// Reads, resolves and validates the scenario (bad input exits 2 before anything is spawned
/// or written).
fn prepare(net: &NetArgs) -> Result<Prepared> {
    let args = &net.run;
    let (file, origin) = bootstrap::read_scenario(
        args.scenario.scenario.as_deref(),
        args.scenario.no_disturbance,
        &args.scenario.disturb,
    )?;
    // Limits that depend on N only come before validation, whose spectra cost O(N³): a huge N
    // is refused at once, and nothing is spawned or written for a network that cannot run.
    bootstrap::check_network_limits(file.network.agents).map_err(BadInput)?;
    let scenario = crate::phase::validate(file, origin)?;
    let clock = Clock::new(&scenario).map_err(|e| BadInput(e.to_string()))?;
    let (scenario, clock) = choose_steps(scenario, clock)?;
    bootstrap::topology(&scenario, net.window).map_err(|e| BadInput(e.to_string()))?;
    let hosts = match &net.hosts {
        None => None,
        Some(file) => {
            let placement =
                Placement::read(file, scenario.n_agents()).map_err(|e| BadInput(e.to_string()))?;
            placement
                .secret()
                .map_err(|e| BadInput(format!("--hosts {}: {e}", file.display())))?;
            Some((placement, sibling("ptbc-host")?))
        }
    };
    // This user's iceoryx2 folder, made or checked before anything is spawned or written: one
    // another user made is an error of the machine (exit 1) that says what to do.
    ipc::iceoryx2_root()?;
    let out = prepare_out_dir(args, Results::Run(&scenario))?;
    let exes = Executables::find()?;
    Ok(Prepared {
        scenario,
        clock,
        out,
        exes,
        hosts,
    })
}

/// The step scale of the run (`ptbc_numerics::step_control`): each try is the estimating pass
/// in this process, so the network runs once, on the scale `ptbc simulate` ends on.
fn choose_steps(scenario: Scenario, clock: Clock) -> Result<(Scenario, Clock)> {
    ptbc_numerics::simulate::choose_steps(&scenario, clock, || false)
        .context("the estimating pass that chooses the step scale")
}

async fn run_async(net: NetArgs, quiet: bool) -> Result<ExitCode> {
    let args = &net.run;
    let Prepared {
        scenario,
        clock,
        out,
        exes,
        hosts,
    } = prepare(&net)?;
    let resolved = ResolvedScenario::of(&scenario, &clock).encode()?;
    let run = RunId::random();
    let n = scenario.n_agents();
    tracing::info!(%run, agents = n, steps = clock.steps(), out = %out.display(), "starting the network");

    let signals = Supervisor::signals()?;
    let started = Instant::now();
    let spawned = spawn::spawn_coordinator(&exes.coordinator, run, n, &out, &net, resolved)?;
    let (mut launched, pgid) = (spawned.launched, spawned.pgid);
    let mut sup = Supervisor::new(
        spawned.stdout,
        pgid,
        signals,
        net.progress_timeout,
        net.startup_timeout,
    );

    // Agents start once the coordinator's services exist ("ready"): their connect timeout then
    // covers the handshake alone, not the coordinator's set-up, which takes seconds for a
    // large N on a loaded machine. A coordinator that fails its set-up ends the run before any
    // agent is started.
    let mut ended = sup.supervise(&mut launched, Phase::Startup).await?;
    if ended.is_none() {
        // A coordinator that was ready and then gave up (its start-up limit passed while this
        // launcher was stopped) gets no agents.
        ended = launched.coordinator.try_wait().ok().flatten();
    }
    if let (None, Some(addr), false) = (ended, net.foxglove, quiet) {
        // The coordinator listens once it is ready: tell the person where to point Foxglove.
        eprintln!(
            "ptbc run: live view on ws://{addr} (Foxglove: Open connection, Foxglove WebSocket)"
        );
    }
    if ended.is_none() && sup.launcher_signal.is_none() {
        let ids: Vec<usize> = match &hosts {
            None => (0..n).collect(),
            Some((p, _)) => p.local_agents().iter().map(|&i| i as usize).collect(),
        };
        spawn::spawn_agents(&mut launched, &exes.agent, run, (n, &ids), pgid, &net).await?;
        if let (Some((_, exe)), Some(file)) = (&hosts, &net.hosts)
            && let Err(e) = spawn::spawn_link(&mut launched, exe, run, n, file, pgid, &net)
        {
            ending::terminate_all(&mut launched, pgid).await;
            let _ = ending::cleanup(run);
            return Err(e);
        }
    }
    let agent_pids: Vec<u32> = launched.agents.iter().filter_map(|a| a.id()).collect();
    let tty = std::io::stderr().is_terminal() && !quiet && !args.json;
    sup.show_progress(tty, quiet, clock.len(), started);
    let coordinator = loop {
        match ended {
            Some(status) => break status,
            None => ended = sup.supervise(&mut launched, Phase::Running).await?,
        }
    };
    sup.finish_progress();
    let ended_at_unix_s = outcome::unix_now();
    sup.drain_lines().await;

    let mut agents = ending::wait_for_agents(&mut launched).await;
    ending::wait_for_link(&mut launched, &mut agents).await;
    ending::terminate_all(&mut launched, pgid).await;
    if let Err(e) = ending::cleanup(run) {
        tracing::warn!("cleaning up run {run}: {e}");
    }
    Ok(outcome::Ending {
        out: &out,
        json: args.json,
        quiet,
        no_plots: args.no_plots,
        coordinator,
        agents,
        verdict: sup.watchdog.verdict.take(),
        launcher_signal: sup.launcher_signal,
        coordinator_reason: sup.coordinator_reason.take(),
        record: outcome::RunRecord {
            scenario: &scenario,
            clock: &clock,
            run_id: run.to_string(),
            coordinator_pid: pgid as u32,
            agent_pids,
            wait_strategy: format!("{:?}", net.wait.strategy()),
            wall_time_s: started.elapsed().as_secs_f64(),
            ended_at_unix_s,
        },
    }
    .report())
}
