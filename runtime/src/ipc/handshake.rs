//! Start-up handshake: the `config` request-response service. (The wait for every agent's
//! `Ready` on `control` is the coordinator's, which checks liveness and signals meanwhile.)
//!
//! An agent sends [`Hello`] on `config`; the coordinator checks run id and agent id and answers
//! with a `[u8]` slice — the bincode (2.x, standard config, serde) of whatever config value the
//! caller supplies — or with a rejection whose payload is a UTF-8 reason. iceoryx2 0.10
//! request-response handles slice responses well (`initial_max_slice_len` plus a power-of-two
//! allocation strategy on the server), so no workaround service is needed.

use std::collections::HashMap;
use std::time::{Duration, Instant};

use iceoryx2::port::DegradationAction;
use iceoryx2::port::client::Client;
use iceoryx2::port::server::Server;
use iceoryx2::prelude::{AllocationStrategy, ServiceName, ipc};
use serde::Serialize;
use serde::de::DeserializeOwned;

use super::messages::{ConfigReplyHeader, Hello};
use super::run::{Node, RunId};
use super::streams::service_names;
use super::topology::{LATE_CONFIG_CLIENTS, config_limits};

type BoxedError = Box<dyn std::error::Error + Send + Sync + 'static>;

/// Why the coordinator turned an agent away. The numeric value is the wire `status`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum RejectReason {
    WrongRunId = 1,
    AgentIdTaken = 2,
    AgentIdOutOfRange = 3,
    /// The caller's config callback refused, or a status this build does not know.
    Other = 4,
}

impl RejectReason {
    fn from_status(status: u32) -> Self {
        match status {
            1 => Self::WrongRunId,
            2 => Self::AgentIdTaken,
            3 => Self::AgentIdOutOfRange,
            _ => Self::Other,
        }
    }
}

/// Failures of the start-up handshake.
#[derive(Debug, thiserror::Error)]
pub enum HandshakeError {
    #[error("service {service:?}: open or create failed: {source}")]
    OpenService {
        service: &'static str,
        #[source]
        source: BoxedError,
    },
    #[error("service {service:?}: creating the {port} failed: {source}")]
    CreatePort {
        service: &'static str,
        port: &'static str,
        #[source]
        source: BoxedError,
    },
    #[error("service {service:?}, agent {agent}: {what} failed: {source}")]
    Transport {
        service: &'static str,
        agent: u32,
        what: &'static str,
        #[source]
        source: BoxedError,
    },
    #[error("agent {agent}: coordinator rejected the hello ({reason:?}): {message}")]
    Rejected {
        agent: u32,
        reason: RejectReason,
        message: String,
    },
    #[error("agent {agent}: no config from the coordinator on {service:?} within {waited:?}{}",
        if *server_seen { "" } else { " (no coordinator server was ever connected)" })]
    Timeout {
        service: &'static str,
        agent: u32,
        waited: Duration,
        server_seen: bool,
    },
    #[error("agent {agent}: config could not be encoded: {source}")]
    Encode {
        agent: u32,
        #[source]
        source: bincode::error::EncodeError,
    },
    #[error(
        "agent {agent}: the encoded config has {len} bytes, more than the {capacity} the config \
         server was created for (pass the longest `encode_config` to ConfigServer::create)"
    )]
    ReplyTooLarge {
        agent: u32,
        len: usize,
        capacity: usize,
    },
    #[error("agent {agent}: config from the coordinator could not be decoded: {source}")]
    Decode {
        agent: u32,
        #[source]
        source: bincode::error::DecodeError,
    },
    #[error("agent {agent}: config has {trailing} trailing bytes after decoding")]
    TrailingBytes { agent: u32, trailing: usize },
    #[error(
        "this run has {} agents, not {requested} (the coordinator's `config` service {}); check --agents",
        actual.map_or_else(|| "fewer".to_owned(), |a| a.to_string()),
        if actual.is_some() { "is sized for that many" } else { "refuses more clients" }
    )]
    AgentCountMismatch {
        requested: u32,
        /// The run's agent count when it can be read from the service.
        actual: Option<u32>,
    },
    #[error(
        "agent {agent}: the run's config service has no free slot (its agents and {late} late \
         callers are connected); try again once other hand-started agents or tools have left"
    )]
    ConfigServiceFull { agent: u32, late: usize },
    #[error("agent {agent}: gave up waiting for the config: {reason}")]
    GaveUp { agent: u32, reason: String },
}

fn config_service() -> Result<ServiceName, HandshakeError> {
    ServiceName::new(service_names::CONFIG).map_err(|e| HandshakeError::OpenService {
        service: service_names::CONFIG,
        source: Box::new(e),
    })
}

fn open_err<E: std::error::Error + Send + Sync + 'static>(e: E) -> HandshakeError {
    HandshakeError::OpenService {
        service: service_names::CONFIG,
        source: Box::new(e),
    }
}

fn port_err<E: std::error::Error + Send + Sync + 'static>(
    port: &'static str,
) -> impl FnOnce(E) -> HandshakeError {
    move |e| HandshakeError::CreatePort {
        service: service_names::CONFIG,
        port,
        source: Box::new(e),
    }
}

fn transport<E: std::error::Error + Send + Sync + 'static>(
    agent: u32,
    what: &'static str,
) -> impl FnOnce(E) -> HandshakeError {
    move |e| HandshakeError::Transport {
        service: service_names::CONFIG,
        agent,
        what,
        source: Box::new(e),
    }
}

fn bincode_config() -> bincode::config::Configuration {
    bincode::config::standard()
}

/// The bytes of agent `agent`'s `config` on the wire, as [`ConfigServer::poll`] sends them:
/// encode every config once, size the server for the longest ([`ConfigServer::create`]) and
/// answer with the same bytes.
pub fn encode_config<T: Serialize>(agent: u32, config: &T) -> Result<Vec<u8>, HandshakeError> {
    bincode::serde::encode_to_vec(config, bincode_config())
        .map_err(|source| HandshakeError::Encode { agent, source })
}

/// Room for a rejection's reason (they are one sentence).
const MIN_REPLY_CAPACITY: usize = 1024;

type ConfigFactory = iceoryx2::service::port_factory::request_response::PortFactory<
    ipc::Service,
    Hello,
    (),
    [u8],
    ConfigReplyHeader,
>;

fn open_config(node: &Node, n_agents: u32, extra: u32) -> Result<ConfigFactory, HandshakeError> {
    let limits = config_limits(n_agents, extra);
    node.service_builder(&config_service()?)
        .request_response::<Hello, [u8]>()
        .response_user_header::<ConfigReplyHeader>()
        .max_servers(1)
        .max_clients(limits.max_clients)
        .max_nodes(limits.max_nodes)
        .max_active_requests_per_client(2)
        .max_response_buffer_size(2)
        .open_or_create()
        .map_err(open_err)
}

/// An agent the [`ConfigServer`] has admitted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Admitted {
    pub agent: u32,
    pub pid: u32,
    /// The agent's `control` publisher ([`Hello::control_publisher`]).
    pub control_publisher: u128,
}

/// The coordinator's side of `config`.
#[derive(Debug)]
pub struct ConfigServer {
    run: RunId,
    n_agents: u32,
    port: Server<ipc::Service, Hello, (), [u8], ConfigReplyHeader>,
    /// Largest reply the static response segment holds.
    capacity: usize,
    /// Agent id → (pid, control publisher) of the admitted agent.
    taken: HashMap<u32, (u32, u128)>,
}

impl ConfigServer {
    /// `extra` reserves client slots for outside tools; agents must pass the same value to
    /// [`ConfigRequest::open`] (use [`crate::ipc::Topology::extra_readers`]).
    ///
    /// `max_reply_len` is the length of the largest [`encode_config`]. The reply segment is static (one
    /// segment of exactly that size): with a growing segment iceoryx2 0.10 keeps bookkeeping
    /// for every possible reallocation, and tearing down a client's connection walks all of it
    /// (tens of ms each at N = 100).
    pub fn create(
        node: &Node,
        run: RunId,
        n_agents: u32,
        extra: u32,
        max_reply_len: usize,
    ) -> Result<Self, HandshakeError> {
        let factory = open_config(node, n_agents, extra)?;
        let capacity = max_reply_len.max(MIN_REPLY_CAPACITY);
        let port = factory
            .server_builder()
            .initial_max_slice_len(capacity)
            .allocation_strategy(AllocationStrategy::Static)
            .set_request_degradation_handler(|_, _| DegradationAction::DegradeAndFail)
            .set_response_degradation_handler(|_, _| DegradationAction::DegradeAndFail)
            .create()
            .map_err(port_err("server"))?;
        Ok(Self {
            run,
            n_agents,
            port,
            capacity,
            taken: HashMap::new(),
        })
    }

    /// Agents admitted so far.
    pub fn admitted(&self) -> Vec<Admitted> {
        let mut v: Vec<_> = self
            .taken
            .iter()
            .map(|(&agent, &(pid, control_publisher))| Admitted {
                agent,
                pid,
                control_publisher,
            })
            .collect();
        v.sort_by_key(|a| a.agent);
        v
    }

    /// Answers all pending hellos without blocking; returns the agents admitted by this call.
    ///
    /// `reply_for` is asked for the encoded config ([`encode_config`]) of an agent that passed
    /// the checks; returning `Err(reason)` rejects it with [`RejectReason::Other`]. A second
    /// hello from the same agent, pid and control publisher (e.g. after a lost response) is
    /// answered again; any other hello for a taken id is rejected as
    /// [`RejectReason::AgentIdTaken`], so the first admission of an id is the one that counts.
    pub fn poll<'a, F>(&mut self, mut reply_for: F) -> Result<Vec<Admitted>, HandshakeError>
    where
        F: FnMut(&Hello) -> Result<&'a [u8], String>,
    {
        let mut admitted = Vec::new();
        while let Some(request) = self
            .port
            .receive()
            .map_err(transport(u32::MAX, "receive"))?
        {
            let hello = *request.payload();
            let verdict = self
                .check(&hello)
                .and_then(|()| reply_for(&hello).map_err(|msg| (RejectReason::Other, msg)));
            let reject: Vec<u8>;
            let (status, bytes) = match verdict {
                Ok(config) => {
                    if config.len() > self.capacity {
                        return Err(HandshakeError::ReplyTooLarge {
                            agent: hello.agent,
                            len: config.len(),
                            capacity: self.capacity,
                        });
                    }
                    (0, config)
                }
                Err((reason, mut msg)) => {
                    tracing::warn!(agent = hello.agent, pid = hello.pid, ?reason, "{msg}");
                    if msg.len() > self.capacity {
                        let mut end = self.capacity;
                        while !msg.is_char_boundary(end) {
                            end -= 1;
                        }
                        msg.truncate(end);
                    }
                    reject = msg.into_bytes();
                    (reason as u32, &reject[..])
                }
            };
            // A failed answer concerns that one caller only (it may have gone away meanwhile);
            // it asks again if it is still there, so the server carries on.
            let sent = match request.loan_slice_uninit(bytes.len()) {
                Ok(mut response) => {
                    *response.user_header_mut() = ConfigReplyHeader {
                        status,
                        _reserved: 0,
                    };
                    response.write_from_slice(bytes).send().map_err(|e| {
                        tracing::warn!(
                            agent = hello.agent,
                            pid = hello.pid,
                            "sending the config answer failed: {e:?}"
                        );
                    })
                }
                Err(e) => {
                    tracing::warn!(
                        agent = hello.agent,
                        pid = hello.pid,
                        "loaning the config answer failed: {e:?}"
                    );
                    Err(())
                }
            };
            let claim = (hello.pid, hello.control_publisher());
            if sent.is_ok() && status == 0 && self.taken.insert(hello.agent, claim).is_none() {
                admitted.push(Admitted {
                    agent: hello.agent,
                    pid: hello.pid,
                    control_publisher: claim.1,
                });
            }
        }
        Ok(admitted)
    }

    fn check(&self, hello: &Hello) -> Result<(), (RejectReason, String)> {
        // Messages use the 1-based agent numbers people type (`--agent 3` is id 2 on the wire).
        let number = u64::from(hello.agent) + 1;
        if hello.run_id != self.run.as_u64() {
            return Err((
                RejectReason::WrongRunId,
                format!(
                    "agent {number} (pid {}) belongs to run {}, this is run {}",
                    hello.pid,
                    RunId::from_u64(hello.run_id),
                    self.run
                ),
            ));
        }
        if hello.agent >= self.n_agents {
            return Err((
                RejectReason::AgentIdOutOfRange,
                format!(
                    "agent {number} is out of range: run {} has agents 1..={}",
                    self.run, self.n_agents
                ),
            ));
        }
        match self.taken.get(&hello.agent) {
            Some(&(pid, publisher))
                if (pid, publisher) != (hello.pid, hello.control_publisher()) =>
            {
                Err((
                    RejectReason::AgentIdTaken,
                    format!(
                        "agent {number} of run {} is already taken by pid {pid} (hello from pid {})",
                        self.run, hello.pid
                    ),
                ))
            }
            _ => Ok(()),
        }
    }
}

/// The config client of an admitted agent. Keep it for the life of the process: when a client
/// goes away, iceoryx2 0.10's server tears down its connection on the next `receive`, which
/// scans the whole response segment — at N = 100 agents dropping their clients right after
/// the handshake this was most of the coordinator's start-up time.
#[derive(Debug)]
pub struct ConfigLease {
    _client: ConfigClient,
}

type ConfigClient = Client<ipc::Service, Hello, (), [u8], ConfigReplyHeader>;

/// How often [`ConfigRequest::ask`] consults its `give_up` check (listing a run's nodes is not
/// free; N agents do it at once).
pub const GIVE_UP_CHECK: Duration = Duration::from_millis(500);

/// An agent's `config` client, open but not asked yet: opening it finds out whether the run has
/// this many agents ([`HandshakeError::AgentCountMismatch`]) before the agent opens anything
/// else of the run (its `control` publisher, whose id goes into the [`Hello`]).
#[derive(Debug)]
pub struct ConfigRequest {
    client: ConfigClient,
}

impl ConfigRequest {
    pub fn open(
        node: &Node,
        n_agents: u32,
        extra: u32,
        agent: u32,
    ) -> Result<Self, HandshakeError> {
        config_client(node, n_agents, extra, agent).map(|client| Self { client })
    }

    /// Sends `hello` and blocks (polling every 200 µs, backing off to 5 ms) until the answer
    /// arrives or `timeout` passes, asking `give_up` every [`GIVE_UP_CHECK`] whether to stop
    /// waiting (e.g. because the coordinator's node died); `Some(reason)` ends the wait with
    /// [`HandshakeError::GaveUp`].
    ///
    /// While no coordinator server is connected the hello is resent every 10 ms, so agents may
    /// be started before the coordinator has opened `config`.
    pub fn ask<T: DeserializeOwned>(
        self,
        hello: Hello,
        timeout: Duration,
        give_up: impl FnMut() -> Option<String>,
    ) -> Result<(T, ConfigLease), HandshakeError> {
        request_config_inner(self.client, hello, timeout, give_up)
    }
}

/// The whole request with a hand-made [`Hello`] and no give-up check (tools, tests).
pub fn request_config_with<T: DeserializeOwned>(
    node: &Node,
    n_agents: u32,
    extra: u32,
    hello: Hello,
    timeout: Duration,
) -> Result<T, HandshakeError> {
    ConfigRequest::open(node, n_agents, extra, hello.agent)?
        .ask(hello, timeout, || None)
        .map(|(c, _)| c)
}

/// The agent's config client, on a `config` service sized for `n_agents`.
fn config_client(
    node: &Node,
    n_agents: u32,
    extra: u32,
    agent: u32,
) -> Result<ConfigClient, HandshakeError> {
    use iceoryx2::prelude::PortFactory as _;
    use iceoryx2::service::builder::request_response::{
        RequestResponseOpenError as Open, RequestResponseOpenOrCreateError as OpenOrCreate,
    };
    // The service of a running coordinator is sized for its N: asking for more clients or
    // nodes than it has fails, and a service with more clients than we expect means a bigger
    // run. Either way `--agents` does not match the run.
    let factory = match open_config(node, n_agents, extra) {
        Err(HandshakeError::OpenService { source, .. })
            if matches!(
                source.downcast_ref::<OpenOrCreate>(),
                Some(OpenOrCreate::RequestResponseOpenError(
                    Open::DoesNotSupportRequestedAmountOfClients
                        | Open::DoesNotSupportRequestedAmountOfNodes
                ))
            ) =>
        {
            return Err(HandshakeError::AgentCountMismatch {
                requested: n_agents,
                actual: None,
            });
        }
        Err(HandshakeError::OpenService { source, .. })
            if matches!(
                source.downcast_ref::<OpenOrCreate>(),
                Some(OpenOrCreate::RequestResponseOpenError(
                    Open::ExceedsMaxNumberOfNodes
                ))
            ) =>
        {
            return Err(HandshakeError::ConfigServiceFull {
                agent,
                late: LATE_CONFIG_CLIENTS,
            });
        }
        other => other?,
    };
    let expected_clients = config_limits(n_agents, extra).max_clients;
    let actual_clients = factory.static_config().max_clients();
    if actual_clients != expected_clients {
        return Err(HandshakeError::AgentCountMismatch {
            requested: n_agents,
            actual: u32::try_from(
                actual_clients.saturating_sub(extra as usize + LATE_CONFIG_CLIENTS),
            )
            .ok(),
        });
    }
    match factory
        .client_builder()
        .set_request_degradation_handler(|_, _| DegradationAction::DegradeAndFail)
        .set_response_degradation_handler(|_, _| DegradationAction::DegradeAndFail)
        .create()
    {
        Ok(c) => Ok(c),
        Err(
            iceoryx2::service::port_factory::client::ClientCreateError::ExceedsMaxSupportedClients,
        ) => Err(HandshakeError::ConfigServiceFull {
            agent,
            late: LATE_CONFIG_CLIENTS,
        }),
        Err(e) => Err(port_err("client")(e)),
    }
}

fn request_config_inner<T: DeserializeOwned>(
    client: ConfigClient,
    hello: Hello,
    timeout: Duration,
    mut give_up: impl FnMut() -> Option<String>,
) -> Result<(T, ConfigLease), HandshakeError> {
    let agent = hello.agent;
    let start = Instant::now();
    let deadline = start + timeout;
    let mut next_check = start + GIVE_UP_CHECK;
    let mut server_seen = false;
    loop {
        let pending = client
            .send_copy(hello)
            .map_err(transport(agent, "send hello"))?;
        let resend_at = Instant::now() + Duration::from_millis(10);
        loop {
            if let Some(response) = pending
                .receive()
                .map_err(transport(agent, "receive config"))?
            {
                let status = response.user_header().status;
                let bytes = response.payload();
                if status != 0 {
                    return Err(HandshakeError::Rejected {
                        agent,
                        reason: RejectReason::from_status(status),
                        message: String::from_utf8_lossy(bytes).into_owned(),
                    });
                }
                let (config, used) =
                    bincode::serde::decode_from_slice::<T, _>(bytes, bincode_config())
                        .map_err(|source| HandshakeError::Decode { agent, source })?;
                if used != bytes.len() {
                    return Err(HandshakeError::TrailingBytes {
                        agent,
                        trailing: bytes.len() - used,
                    });
                }
                drop(response);
                drop(pending);
                return Ok((config, ConfigLease { _client: client }));
            }
            let now = Instant::now();
            if now >= next_check {
                next_check = now + GIVE_UP_CHECK;
                if let Some(reason) = give_up() {
                    return Err(HandshakeError::GaveUp { agent, reason });
                }
            }
            if now >= deadline {
                return Err(HandshakeError::Timeout {
                    service: service_names::CONFIG,
                    agent,
                    waited: now - start,
                    server_seen,
                });
            }
            let connected = pending.number_of_server_connections() > 0;
            server_seen |= connected;
            if !connected && now >= resend_at {
                break;
            }
            // Poll fast at first (the answer usually comes within a millisecond), then back
            // off: N agents polling every 200 µs would starve a coordinator on a loaded machine.
            let waited = now - start;
            std::thread::sleep(if waited < Duration::from_millis(20) {
                Duration::from_micros(200)
            } else if waited < Duration::from_millis(500) {
                Duration::from_millis(1)
            } else {
                Duration::from_millis(5)
            });
        }
    }
}
