//! Admission: the config handshake (every agent's bootstrap encoded once, answered with the
//! same bytes however often it asks) and the wait until all N agents have reported ready.

use crate::control::{Control, ControlReader, stop_reason};
use crate::peer_watch::PeerWatch;
use crate::stop::{Stop, agent_label, check_signal};
use ptbc_numerics::Scenario;
use ptbc_runtime::bootstrap::{self, AgentBootstrap};
use ptbc_runtime::ipc::{self, Admitted, ConfigServer, HandshakeError, Topology};
use std::time::{Duration, Instant};

/// How often start-up checks that admitted agents are still alive (listing N nodes is not
/// free on a loaded machine).
const ADMIT_LIVENESS_CHECK: Duration = Duration::from_millis(500);

/// Every agent's encoded bootstrap, in agent order.
pub fn encode_bootstraps(
    scenario: &Scenario,
    topo: &Topology,
    stall_timeout_ms: u64,
) -> Result<Vec<Vec<u8>>, HandshakeError> {
    (0..scenario.n_agents())
        .map(|i| {
            let boot = AgentBootstrap::for_agent(scenario, topo, i, stall_timeout_ms);
            ipc::encode_config(i as u32, &boot)
        })
        .collect()
}

/// The coordinator's side of the config handshake.
#[derive(Debug)]
pub struct Admission {
    server: ConfigServer,
    replies: Vec<Vec<u8>>,
}

impl Admission {
    pub fn new(server: ConfigServer, replies: Vec<Vec<u8>>) -> Self {
        Self { server, replies }
    }

    /// Answers pending config requests: admits agents during start-up, and rejects every
    /// later hello (the id is taken, out of range, or of another run) with a reason the
    /// hand-started agent prints.
    pub fn answer_hellos(&mut self) -> Result<Vec<Admitted>, HandshakeError> {
        let replies = &self.replies;
        self.server.poll(|hello| {
            replies
                .get(hello.agent as usize)
                .map(Vec::as_slice)
                .ok_or_else(|| format!("agent id {} is not of this run", hello.agent))
        })
    }

    /// Answers config requests and waits until every agent reported ready (each from its own
    /// control publisher, made known to `control` as it is admitted).
    pub fn admit(
        &mut self,
        control: &mut ControlReader,
        watch: &mut PeerWatch,
        startup_timeout: f64,
    ) -> Result<(), Stop> {
        let n = watch.pids.len();
        let deadline = Instant::now() + Duration::from_secs_f64(startup_timeout.max(0.1));
        let mut ready = vec![false; n];
        let mut last_liveness = Instant::now();
        loop {
            check_signal()?;
            let admitted = self
                .answer_hellos()
                .map_err(|e| Stop::Failed(format!("config handshake: {e}")))?;
            for a in admitted {
                tracing::debug!(agent = a.agent + 1, pid = a.pid, "admitted");
                watch.pids[a.agent as usize] = a.pid;
                control.admit(&a);
            }
            read_ready(control, &mut ready)?;
            if ready.iter().all(|&r| r) {
                tracing::info!("all {n} agents connected and ready");
                return Ok(());
            }
            if last_liveness.elapsed() >= ADMIT_LIVENESS_CHECK {
                last_liveness = Instant::now();
                watch.check_admitted_alive()?;
            }
            if Instant::now() > deadline {
                let missing: Vec<String> = (0..n)
                    .filter(|&i| !ready[i])
                    .map(|i| (i + 1).to_string())
                    .collect();
                return Err(Stop::Failed(format!(
                    "agents {} did not connect and report ready within {} s",
                    missing.join(", "),
                    startup_timeout
                )));
            }
            // Config requests do not wake the listener; poll them with a bounded sleep.
            std::thread::sleep(Duration::from_micros(300));
        }
    }
}

/// Marks the agents whose `Ready` has come; an abort or a stop request ends the start-up.
fn read_ready(control: &mut ControlReader, ready: &mut [bool]) -> Result<(), Stop> {
    let n = ready.len();
    while let Some(msg) = control
        .try_next()
        .map_err(|e| Stop::Failed(format!("control stream: {e}")))?
    {
        match msg {
            Control::Ready(agent) => {
                if let Some(r) = ready.get_mut(agent as usize) {
                    *r = true;
                }
            }
            Control::Abort(f) => {
                return Err(Stop::Failed(format!(
                    "{} {} during start-up",
                    agent_label(f.agent, n, f.pid),
                    bootstrap::describe_abort_code(f.code)
                )));
            }
            Control::Stop { pid } => {
                return Err(Stop::Requested(stop_reason(pid, "during start-up")));
            }
        }
    }
    Ok(())
}
