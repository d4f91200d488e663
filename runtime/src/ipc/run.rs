//! The run namespace: [`RunId`], the iceoryx2 [`Config`] of a run, node creation, and the
//! process-wide set-up iceoryx2 needs (log level, signal dispositions).

use std::fmt;
use std::hash::{BuildHasher, Hasher};
use std::str::FromStr;
use std::sync::Once;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use iceoryx2::prelude::{
    CallbackProgression, Config, FileName, LogLevel, NodeBuilder, NodeName, Path as IoxPath,
    SemanticString, SignalHandlingMode, WaitSetBuilder, ipc, set_log_level,
};

use super::root::{RootError, iceoryx2_root};

/// An iceoryx2 node living in the process-local (non thread-safe) IPC flavour.
pub type Node = iceoryx2::node::Node<ipc::Service>;

/// Node name of the coordinator process.
pub const COORDINATOR_NODE: &str = "ptbc-coordinator";

/// Prefix that every ptbc run puts in front of its iceoryx2 files.
pub(crate) const PREFIX_HEAD: &str = "ptbc_";

/// Node name of the coordinator's control subscriber (a node of its own: see
/// `create_receiver_node` in this file).
pub const COORDINATOR_CONTROL_NODE: &str = "ptbc-coordinator-control";

/// Node name of agent `i`.
pub fn agent_node_name(agent: u32) -> String {
    format!("ptbc-agent-{agent}")
}

/// Identifier of one run; separates the iceoryx2 resources of concurrent runs.
#[derive(Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct RunId(u64);

/// A string that is not a run id.
#[derive(Debug, thiserror::Error)]
#[error(
    "invalid run id {input:?}: {reason} (expected exactly 16 hex digits, e.g. 00c0ffee12345678)"
)]
pub struct RunIdParseError {
    input: String,
    reason: &'static str,
}

impl RunId {
    /// A fresh random run id.
    ///
    /// Std's `RandomState` is seeded from the OS per process; mixing in time, pid and a counter
    /// makes ids distinct even for several runs started by one process in the same instant.
    pub fn random() -> Self {
        static COUNTER: AtomicU64 = AtomicU64::new(0);
        let mut h = std::hash::RandomState::new().build_hasher();
        let nanos = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map(|d| d.as_nanos())
            .unwrap_or(0);
        h.write_u128(nanos);
        h.write_u32(std::process::id());
        h.write_u64(COUNTER.fetch_add(1, Ordering::Relaxed));
        Self(h.finish())
    }

    pub const fn from_u64(value: u64) -> Self {
        Self(value)
    }

    pub const fn as_u64(self) -> u64 {
        self.0
    }

    /// The iceoryx2 `global.prefix` of this run, `ptbc_<16 hex>_`.
    pub fn prefix(self) -> String {
        format!("{PREFIX_HEAD}{self}_")
    }

    /// Recognises a file name of this crate's namespace and returns its run id.
    pub(crate) fn from_file_name(name: &str) -> Option<Self> {
        let rest = name.strip_prefix(PREFIX_HEAD)?;
        let (hex, tail) = (rest.get(..16)?, rest.get(16..)?);
        if !tail.starts_with('_') {
            return None;
        }
        hex.parse().ok()
    }
}

impl fmt::Display for RunId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:016x}", self.0)
    }
}

impl fmt::Debug for RunId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "RunId({self})")
    }
}

impl FromStr for RunId {
    type Err = RunIdParseError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let err = |reason| RunIdParseError {
            input: s.to_owned(),
            reason,
        };
        if s.len() != 16 {
            return Err(err("wrong length"));
        }
        if !s.bytes().all(|b| b.is_ascii_hexdigit()) {
            return Err(err("not a hex number"));
        }
        u64::from_str_radix(s, 16)
            .map(Self)
            .map_err(|_| err("not a hex number"))
    }
}

/// Failures while setting up a run's namespace or a node in it.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error("run {run}: prefix {prefix:?} is not a valid iceoryx2 file name")]
    Prefix { run: RunId, prefix: String },
    #[error("run {run}: node name {name:?} is invalid (at most 128 chars)")]
    NodeName { run: RunId, name: String },
    #[error(transparent)]
    Root(#[from] RootError),
    #[error("the iceoryx2 root {root:?} is not a valid iceoryx2 path (at most 255 bytes)")]
    RootPath { root: String },
    #[error(
        "run {run}: creating node {name:?} failed: {source} (check permissions on /dev/shm and {root}, and `ulimit -n`)"
    )]
    CreateNode {
        run: RunId,
        name: String,
        root: String,
        #[source]
        source: iceoryx2::node::NodeCreationFailure,
    },
}

/// The iceoryx2 configuration of a run.
///
/// Built from `Config::default()` instead of the global config on purpose: no config file of the
/// machine or user can change limits or paths under us, and iceoryx2 does not print its "No config
/// file was loaded" warning (it only does so when the global config is looked up). The root path
/// is this user's own ([`super::iceoryx2_root`]), so runs of different users never meet.
pub fn run_config(run: RunId) -> Result<Config, RunError> {
    // Every iceoryx2 call of ptbc gets its config here, so this is where its logging is set.
    init_iceoryx2_logging();
    let prefix = run.prefix();
    let mut cfg = Config::default();
    let root = iceoryx2_root()?.to_string_lossy();
    let root_path = IoxPath::new(root.as_bytes()).map_err(|_| RunError::RootPath {
        root: root.clone().into_owned(),
    })?;
    cfg.global.set_root_path(&root_path);
    cfg.global.prefix = FileName::new(prefix.as_bytes()).map_err(|_| RunError::Prefix {
        run,
        prefix: prefix.clone(),
    })?;
    // Start-up of large runs opens many services at once; the 1 s default was measured to be
    // tight at N = 100 on two cores.
    cfg.global.creation_timeout = Duration::from_secs(5);
    // iceoryx2 scans for dead nodes whenever a node is created or dropped and whenever a
    // service is opened; each scan reads every node's details file, so N agents opening ~13
    // services each cost O(N²) file reads (most of the start-up at N = 100). A run's prefix is
    // fresh, so there is nothing to find at start-up; dead peers are cleaned where a death is
    // suspected (`cleanup_dead_nodes`), and `ptbc run`/`ptbc clean` remove the run's files.
    cfg.global.node.cleanup_dead_nodes_on_creation = false;
    cfg.global.node.cleanup_dead_nodes_on_destruction = false;
    cfg.global.service.cleanup_dead_nodes_on_open = false;
    // Expired-connection slots (a publisher that left with samples unread) are preallocated per
    // subscriber: at iceoryx2's default of 128 they were 120 MB of the coordinator's heap at
    // N = 256 (heaptrack: its 256 telemetry subscribers). Every subscriber on a node of this
    // config reads a service with a single publisher, so the floor (the borrowed samples, which
    // iceoryx2 raises it to anyway) holds every connection that can expire. The control service
    // has a publisher per agent; its subscriber lives on a node of its own
    // ([`create_receiver_node`]).
    cfg.defaults
        .publish_subscribe
        .subscriber_expired_connection_buffer = cfg
        .defaults
        .publish_subscribe
        .subscriber_max_borrowed_samples;
    // The same for clients: the only one is an agent's `config` client, of a service with one
    // server, so one connection can ever expire. At the default of 128 every agent built and
    // zeroed 129 connection slots when it opened the client, 4 % of an agent's CPU in a
    // 256-agent start-up (perf, `MetaSlotMap::new` under `Client::new`).
    cfg.defaults
        .request_response
        .client_expired_connection_buffer = cfg
        .defaults
        .request_response
        .max_borrowed_responses_per_pending_response;
    Ok(cfg)
}

/// Creates the node `name` in the namespace of `run`.
///
/// Signal handling: the node is created with [`SignalHandlingMode::Disabled`], and before the
/// first node of the process is created the process' signal dispositions are pinned (see
/// `pin_signal_dispositions` in this file). Result: SIGINT/SIGTERM do whatever the *process* set up — the
/// default (terminate) unless the binary installs its own handler — and no iceoryx2 call ever
/// swallows them. Binaries that want a graceful stop install a handler that sets a flag and
/// check the flag inside their wait conditions (see [`crate::ipc::WaitStrategy`]).
pub fn create_node(run: RunId, name: &str) -> Result<Node, RunError> {
    create_node_with(run, name, run_config(run)?)
}

/// [`create_node`] for a subscriber of a service with up to `publishers` publishers: when they
/// all leave at once with samples unread (the agents of a failing run), each connection keeps
/// its samples until read, where the floor of [`run_config`] would discard them ("Expired
/// connection buffer exceeded").
pub(crate) fn create_receiver_node(
    run: RunId,
    name: &str,
    publishers: usize,
) -> Result<Node, RunError> {
    let mut cfg = run_config(run)?;
    let pubsub = &mut cfg.defaults.publish_subscribe;
    pubsub.subscriber_expired_connection_buffer =
        publishers.max(pubsub.subscriber_max_borrowed_samples);
    create_node_with(run, name, cfg)
}

fn create_node_with(run: RunId, name: &str, cfg: Config) -> Result<Node, RunError> {
    init_iceoryx2_logging();
    pin_signal_dispositions();
    let node_name = NodeName::new(name).map_err(|_| RunError::NodeName {
        run,
        name: name.to_owned(),
    })?;
    let node = NodeBuilder::new()
        .name(&node_name)
        .config(&cfg)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|source| RunError::CreateNode {
            run,
            name: name.to_owned(),
            root: String::from_utf8_lossy(cfg.global.root_path().as_bytes()).into_owned(),
            source,
        })?;
    restrict_global_mgmt(run);
    Ok(node)
}

/// The end of the name in `/dev/shm` of a run's global management segment, after the prefix
/// (iceoryx2 0.10.0: the hash of its type name, `_node`, the package version and
/// `.global_mgmt`; pinned by a test).
const GLOBAL_MGMT_TAIL: &str = "9204dd183d1c4d8e1ff592a30766ffa6765aa8b5_node.0_10_0.global_mgmt";

/// The run's global management segment in `/dev/shm`: the name iceoryx2 0.10.0 gives it, or
/// else any file of the run ending in `.global_mgmt`.
pub(crate) fn global_mgmt_files(run: RunId) -> Vec<std::path::PathBuf> {
    let shm = std::path::Path::new("/dev/shm");
    let prefix = run.prefix();
    let known = shm.join(format!("{prefix}{GLOBAL_MGMT_TAIL}"));
    if known.exists() {
        return vec![known];
    }
    std::fs::read_dir(shm)
        .map(|rd| {
            rd.flatten()
                .filter(|e| {
                    e.file_name()
                        .to_str()
                        .is_some_and(|n| n.starts_with(&prefix) && n.ends_with(".global_mgmt"))
                })
                .map(|e| e.path())
                .collect()
        })
        .unwrap_or_default()
}

/// Makes the run's global management segment 0600 like every other file of the run.
///
/// iceoryx2 creates it readable and writable by everybody on purpose (`enable_global_access`,
/// for domains shared by several users); a ptbc run is one user's, and another user's process
/// must not be able to map it (it holds the counter from which node ids are made). The first
/// node of the run creates it, so that node's process narrows it at once; later nodes find it
/// narrowed. Opened without following symlinks and changed only when it is this user's.
fn restrict_global_mgmt(run: RunId) {
    use rustix::fs::{Mode, OFlags};
    let private = Mode::RUSR | Mode::WUSR;
    let permissions = Mode::RWXU | Mode::RWXG | Mode::RWXO;
    for path in global_mgmt_files(run) {
        let Ok(fd) = rustix::fs::open(
            &path,
            OFlags::RDONLY | OFlags::NOFOLLOW | OFlags::CLOEXEC,
            Mode::empty(),
        ) else {
            continue;
        };
        let Ok(st) = rustix::fs::fstat(&fd) else {
            continue;
        };
        if st.st_uid == rustix::process::geteuid().as_raw()
            && Mode::from_raw_mode(st.st_mode) & permissions != private
            && let Err(e) = rustix::fs::fchmod(&fd, private)
        {
            tracing::warn!("could not make {} private (mode 0600): {e}", path.display());
        }
    }
}

/// Sets iceoryx2's own log level once per process.
///
/// iceoryx2 logs through its own console logger, not through `tracing`. Its level is taken from
/// `IOX2_LOG_LEVEL` if set, else from an `iceoryx2=<level>` directive or a bare global level in
/// `RUST_LOG`, else `warn` (iceoryx2's `info` default is chatty at start-up).
pub fn init_iceoryx2_logging() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        let level = std::env::var("IOX2_LOG_LEVEL")
            .ok()
            .and_then(|v| parse_level(&v))
            .or_else(|| {
                std::env::var("RUST_LOG")
                    .ok()
                    .and_then(|v| level_from_rust_log(&v))
            })
            .unwrap_or(LogLevel::Warn);
        // ptbc passes its own config to every iceoryx2 call, but iceoryx2 falls back to its
        // global config when it cleans up a dead node that never wrote its details, and
        // loading that one warns "No config file was loaded" (there is none, by design). Load
        // it here, quietly, so the warning cannot appear in the middle of a run's output.
        set_log_level(LogLevel::Error);
        let _ = Config::global_config();
        set_log_level(level);
    });
}

fn parse_level(s: &str) -> Option<LogLevel> {
    match s.trim().to_ascii_lowercase().as_str() {
        "trace" => Some(LogLevel::Trace),
        "debug" => Some(LogLevel::Debug),
        "info" => Some(LogLevel::Info),
        "warn" | "warning" => Some(LogLevel::Warn),
        "error" => Some(LogLevel::Error),
        "fatal" | "off" => Some(LogLevel::Fatal),
        _ => None,
    }
}

fn level_from_rust_log(spec: &str) -> Option<LogLevel> {
    let mut global = None;
    for directive in spec.split(',') {
        match directive.split_once('=') {
            Some((target, level)) if target.trim().starts_with("iceoryx2") => {
                return parse_level(level);
            }
            Some(_) => {}
            None => global = parse_level(directive).or(global),
        }
    }
    global
}

/// Signals for which iceoryx2's internal `SignalHandler` installs a recording-only handler the
/// first time it is touched (iceoryx2-bb-posix 0.10, `NonFatalFetchableSignal`).
const IOX2_CAPTURED_SIGNALS: [libc::c_int; 12] = [
    libc::SIGCONT,
    libc::SIGABRT,
    libc::SIGINT,
    libc::SIGQUIT,
    libc::SIGTERM,
    libc::SIGTSTP,
    libc::SIGTTIN,
    libc::SIGTTOU,
    libc::SIGUSR1,
    libc::SIGPROF,
    libc::SIGURG,
    libc::SIGVTALRM,
];

/// Makes sure iceoryx2 never changes this process' signal dispositions.
///
/// Why: iceoryx2 0.10 has a lazily created, process-wide `SignalHandler` singleton. The first
/// call that touches it (a `WaitSet` wait, `Node::wait` in `HandleTerminationRequests` mode,
/// zero-filling a fresh shared-memory segment) replaces the handlers of the 12 signals above by
/// one that only *records* the signal — from then on SIGINT/SIGTERM no longer stop the process
/// and a handler the binary installed earlier is silently replaced. We therefore touch the
/// singleton once, right here (an empty `WaitSet` wait with zero timeout, which checks for a
/// termination request before it fails with `NoAttachments`), and restore the dispositions that
/// were in force before. The singleton is never re-initialised, so later iceoryx2 calls leave
/// the dispositions alone and whatever the binary installs afterwards stays in force.
///
/// The dispositions are saved and restored with raw `libc::sigaction`: whatever handler is in
/// force (the binary's, tokio's, the default) must come back exactly, flags and mask included,
/// and no safe wrapper can hand back an arbitrary disposition (rustix has no `sigaction`;
/// signal-hook only registers its own handlers).
fn pin_signal_dispositions() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        let mut saved: Vec<(libc::c_int, libc::sigaction)> = Vec::new();
        for sig in IOX2_CAPTURED_SIGNALS {
            // SAFETY: querying only (null new action); `old` is a plain C struct we own.
            let mut old: libc::sigaction = unsafe { std::mem::zeroed() };
            // SAFETY: as above: a null new action only reads the disposition into `old`.
            let rc = unsafe { libc::sigaction(sig, std::ptr::null(), &mut old) };
            if rc == 0 {
                saved.push((sig, old));
            }
        }
        match WaitSetBuilder::new()
            .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
            .create::<ipc::Service>()
        {
            Ok(ws) => {
                // Expected to fail with NoAttachments; the side effect is the point.
                let _ = ws.wait_and_process_once_with_timeout(
                    |_| CallbackProgression::Continue,
                    Duration::ZERO,
                );
            }
            Err(e) => tracing::warn!(
                "could not create a WaitSet to pin signal dispositions ({e:?}); iceoryx2 may \
                 later take over SIGINT/SIGTERM"
            ),
        }
        for (sig, old) in saved {
            // SAFETY: re-installs exactly the action the kernel reported for this signal.
            let rc = unsafe { libc::sigaction(sig, &old, std::ptr::null_mut()) };
            if rc != 0 {
                tracing::warn!("could not restore the disposition of signal {sig}");
            }
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn run_id_round_trip_and_errors() {
        let id = RunId::random();
        let s = id.to_string();
        assert_eq!(s.len(), 16);
        assert_eq!(s.parse::<RunId>().ok(), Some(id));
        assert_eq!(
            "00000000000000ff".parse::<RunId>().ok(),
            Some(RunId::from_u64(255))
        );
        let e = "xyz".parse::<RunId>().err().map(|e| e.to_string());
        assert!(e.is_some_and(|m| m.contains("wrong length") && m.contains("\"xyz\"")));
        assert!("000000000000000g".parse::<RunId>().is_err());
        assert!("+00000000000000f".parse::<RunId>().is_err());
        assert_ne!(RunId::random(), RunId::random());
        assert_eq!(id.prefix(), format!("ptbc_{s}_"));
        assert_eq!(
            RunId::from_file_name(&format!("ptbc_{s}_abc.service")),
            Some(id)
        );
        assert_eq!(RunId::from_file_name("ptbc_short_x"), None);
    }

    #[test]
    fn rust_log_mapping() {
        assert_eq!(level_from_rust_log("info"), Some(LogLevel::Info));
        assert_eq!(
            level_from_rust_log("debug,iceoryx2=error"),
            Some(LogLevel::Error)
        );
        assert_eq!(level_from_rust_log("ptbc=trace"), None);
    }
}
