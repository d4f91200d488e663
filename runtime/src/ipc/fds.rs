//! File-descriptor budget of a process: estimate, check and raise `RLIMIT_NOFILE`.
//!
//! iceoryx2 keeps a descriptor open per shared-memory segment it maps, per connection and per
//! event socket, and when it runs out it reports a misleading `InternalFailure` while creating
//! a service or port. So processes check their budget before they open their ports.

use super::topology::Topology;
use rustix::process::{Resource, Rlimit, getrlimit, setrlimit};

/// Ports (and their connections) a process will hold.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PortCounts {
    pub nodes: usize,
    /// Distinct services opened.
    pub services: usize,
    pub publishers: usize,
    pub subscribers: usize,
    /// Sum over this process' subscribers of the publishers each is connected to.
    pub subscriber_connections: usize,
    /// Sum over this process' publishers of the subscribers each delivers to.
    pub publisher_connections: usize,
    pub notifiers: usize,
    pub listeners: usize,
    /// Request-response clients plus servers.
    pub clients_and_servers: usize,
}

// Costs measured with /proc/self/fd on iceoryx2 0.10 (see tests `fd_costs`), rounded up.
const BASE: usize = 32; // stdio, the executable's own files, tracing, sockets of the binary
const PER_NODE: usize = 4;
const PER_SERVICE: usize = 2;
const PER_PUBLISHER: usize = 3;
const PER_SUBSCRIBER: usize = 1;
const PER_SUBSCRIBER_CONNECTION: usize = 2;
const PER_PUBLISHER_CONNECTION: usize = 1;
const PER_NOTIFIER: usize = 3;
const PER_LISTENER: usize = 3;
const PER_CLIENT_OR_SERVER: usize = 6;

impl PortCounts {
    /// The ports of agent `agent` in `topology` (its config client included).
    pub fn agent(topology: &Topology, agent: u32) -> Self {
        let deg = topology.neighbours(agent).len();
        let readers = topology.readers_of(agent).len();
        let x = topology.extra_readers() as usize;
        Self {
            nodes: 1,
            // clock, own xhat, neighbours' xhat, telemetry, own wake, readers' wakes,
            // coordinator/wake, control, config
            services: 1 + 1 + deg + 1 + 1 + readers + 1 + 1 + 1,
            publishers: 3,
            subscribers: 1 + deg,
            subscriber_connections: 1 + deg,
            publisher_connections: (readers + x) + (1 + x) + (1 + x),
            notifiers: readers + 1,
            listeners: 1,
            clients_and_servers: 1,
        }
    }

    /// The ports of the coordinator (clock, metrics, control, config, N telemetry readers,
    /// N agent wakers, its own listener).
    pub fn coordinator(topology: &Topology) -> Self {
        Self::coordinator_for(
            topology.n_agents() as usize,
            topology.extra_readers() as usize,
        )
    }

    /// [`Self::coordinator`] from the number of agents and extra reader slots alone: the
    /// coordinator's ports do not depend on the graph, so a launcher can check its budget
    /// before the scenario (and its O(N³) spectra) is validated.
    pub fn coordinator_for(n: usize, x: usize) -> Self {
        Self {
            // Its own and the control subscriber's (`COORDINATOR_CONTROL_NODE`).
            nodes: 2,
            services: 5 + 2 * n,
            publishers: 2,
            subscribers: 1 + n,
            subscriber_connections: 2 * n,
            publisher_connections: (n + x) + (1 + x),
            notifiers: n,
            listeners: 1,
            clients_and_servers: 1,
        }
    }

    /// Element-wise sum (e.g. several nodes in one test process).
    pub fn plus(self, o: Self) -> Self {
        Self {
            nodes: self.nodes + o.nodes,
            services: self.services + o.services,
            publishers: self.publishers + o.publishers,
            subscribers: self.subscribers + o.subscribers,
            subscriber_connections: self.subscriber_connections + o.subscriber_connections,
            publisher_connections: self.publisher_connections + o.publisher_connections,
            notifiers: self.notifiers + o.notifiers,
            listeners: self.listeners + o.listeners,
            clients_and_servers: self.clients_and_servers + o.clients_and_servers,
        }
    }
}

/// Descriptors a process with these ports needs, including a reserve for everything else.
pub fn estimate_fds(c: &PortCounts) -> u64 {
    let n = BASE
        + PER_NODE * c.nodes
        + PER_SERVICE * c.services
        + PER_PUBLISHER * c.publishers
        + PER_SUBSCRIBER * c.subscribers
        + PER_SUBSCRIBER_CONNECTION * c.subscriber_connections
        + PER_PUBLISHER_CONNECTION * c.publisher_connections
        + PER_NOTIFIER * c.notifiers
        + PER_LISTENER * c.listeners
        + PER_CLIENT_OR_SERVER * c.clients_and_servers;
    n as u64
}

/// The descriptor limit after [`ensure_fd_limit`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FdLimit {
    pub needed: u64,
    /// Soft limit now in force, [`UNLIMITED`] for none.
    pub soft: u64,
    /// Hard limit, [`UNLIMITED`] for none.
    pub hard: u64,
    /// Whether this call raised the soft limit.
    pub raised: bool,
}

/// The descriptor budget cannot be met.
#[derive(Debug, thiserror::Error)]
pub enum FdLimitError {
    #[error(
        "this process needs about {needed} file descriptors but the hard limit RLIMIT_NOFILE is {hard}; \
         raise it (as root: `ulimit -Hn {needed}` in the launching shell, or `nofile` in \
         /etc/security/limits.conf / `LimitNOFILE=` for systemd), then `ulimit -n {needed}`"
    )]
    HardLimitTooLow { needed: u64, soft: u64, hard: u64 },
    #[error(
        "raising the soft limit RLIMIT_NOFILE from {soft} to {needed} failed: {source}; run `ulimit -n {needed}` before starting"
    )]
    Set {
        needed: u64,
        soft: u64,
        #[source]
        source: std::io::Error,
    },
}

/// A limit of [`FdLimit`] that is not limited (`RLIM_INFINITY`).
pub const UNLIMITED: u64 = u64::MAX;

/// Makes sure the soft `RLIMIT_NOFILE` is at least `needed`, raising it up to the hard limit.
pub fn ensure_fd_limit(needed: u64) -> Result<FdLimit, FdLimitError> {
    let lim = getrlimit(Resource::Nofile);
    let soft = lim.current.unwrap_or(UNLIMITED);
    let hard = lim.maximum.unwrap_or(UNLIMITED);
    if soft >= needed && soft != 0 {
        return Ok(FdLimit {
            needed,
            soft,
            hard,
            raised: false,
        });
    }
    if lim.maximum.is_some_and(|h| h < needed) {
        return Err(FdLimitError::HardLimitTooLow { needed, soft, hard });
    }
    let new = Rlimit {
        current: Some(needed),
        maximum: lim.maximum,
    };
    setrlimit(Resource::Nofile, new).map_err(|e| FdLimitError::Set {
        needed,
        soft,
        source: e.into(),
    })?;
    Ok(FdLimit {
        needed,
        soft: needed,
        hard,
        raised: true,
    })
}

/// Descriptors this process has open now (Linux `/proc/self/fd`), for diagnostics.
pub fn open_fd_count() -> Option<usize> {
    // The directory handle of the listing itself is one of the entries.
    std::fs::read_dir("/proc/self/fd")
        .ok()
        .map(|rd| rd.count().saturating_sub(1))
}
