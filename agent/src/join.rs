//! Joining a run: the agent's iceoryx2 node and the config handshake with the coordinator,
//! with a message for each way it can fail (rejected, wrong `--agents`, no such run, the
//! coordinator gone). Then the agent steps through the grid ([`crate::step_loop`]).

use crate::error::{AgentError, Outcome};
use crate::step_loop::StepLoop;
use crate::wait::CoordinatorWatch;
use anyhow::{Context, anyhow};
use ptbc_runtime::bootstrap::{self, AgentBootstrap};
use ptbc_runtime::ipc::{
    self, ControlPublisher, HandshakeError, Hello, PeerState, RunId, WaitStrategy,
};
use std::time::Duration;

use crate::Args;

/// Joins run `run` as agent `args.agent` and runs it to its end.
pub fn join(args: &Args, run: RunId, strategy: WaitStrategy) -> Result<Outcome, AgentError> {
    let id = args.agent - 1;
    let node = ipc::create_node(run, &ipc::agent_node_name(id))
        .with_context(|| format!("creating the iceoryx2 node of agent {}", args.agent))?;
    let mut watch = CoordinatorWatch::new(run, args.coordinator_pid);
    let (boot, lease, control) = ask_for_config(&node, run, args, &mut watch)?;
    let actual = boot.topology.n_agents();
    if actual != args.process.agents {
        return Err(AgentError::BadArgs(format!(
            "--agents {} does not match run {run}, which has {actual} agents",
            args.process.agents
        )));
    }
    watch.learn_pid(boot.coordinator_pid);
    let outcome = StepLoop::start(&node, run, boot, control, strategy, watch)?.run();
    drop(lease);
    outcome
}

/// The config handshake. The coordinator may start after us (a hand-started agent); once
/// seen, its death ends the wait at once. The hello carries the id of this agent's `control`
/// publisher, made for it here: the coordinator takes this agent's `Ready` and `Abort` from
/// that publisher only.
fn ask_for_config(
    node: &ipc::Node,
    run: RunId,
    args: &Args,
    watch: &mut CoordinatorWatch,
) -> Result<(AgentBootstrap, ipc::ConfigLease, ControlPublisher), AgentError> {
    let timeout = Duration::from_secs_f64(args.connect_timeout);
    let give_up = || watch.check().err();
    let (id, extra) = (args.agent - 1, bootstrap::EXTRA_READERS);
    let request = ipc::ConfigRequest::open(node, args.process.agents, extra, id)
        .map_err(|e| handshake_failed(run, args, e))?;
    let control = ControlPublisher::for_run(node, args.process.agents, extra, id)
        .context("creating the control publisher")?;
    let hello = Hello::new(run.as_u64(), id, control.id());
    let (boot, lease) = request
        .ask(hello, timeout, give_up)
        .map_err(|e| handshake_failed(run, args, e))?;
    Ok((boot, lease, control))
}

/// What a failed handshake means for the agent (and its exit code).
fn handshake_failed(run: RunId, args: &Args, e: HandshakeError) -> AgentError {
    match e {
        HandshakeError::Rejected { message, .. } => AgentError::Rejected(message),
        e @ HandshakeError::AgentCountMismatch { .. } => {
            AgentError::BadArgs(format!("cannot join run {run}: {e}"))
        }
        HandshakeError::GaveUp { reason, .. } => {
            AgentError::CoordinatorGone(format!("{reason} (during the config handshake)"))
        }
        HandshakeError::Timeout {
            server_seen: false,
            waited,
            ..
        } => {
            let others = live_runs(run);
            AgentError::NoSuchRun(format!(
                "no coordinator of run {run} answered within {:.1} s: no such run is going on \
                 here; check --run-id (`ptbc run` logs it at start-up, summary.json has it){}",
                waited.as_secs_f64(),
                if others.is_empty() {
                    " — no ptbc run is going on right now".to_owned()
                } else {
                    format!(" — runs going on now: {}", others.join(", "))
                }
            ))
        }
        e => anyhow!(e)
            .context(format!(
                "asking the coordinator of run {run} for the configuration of agent {}",
                args.agent
            ))
            .into(),
    }
}

/// Runs with a live coordinator on this machine, for the "no such run" message.
fn live_runs(except: RunId) -> Vec<String> {
    ipc::list_runs()
        .unwrap_or_default()
        .into_iter()
        .filter(|&r| r != except)
        .filter(|&r| {
            matches!(
                ipc::peer_state(r, ipc::COORDINATOR_NODE),
                Ok(Some(PeerState::Alive))
            )
        })
        .map(|r| r.to_string())
        .collect()
}
