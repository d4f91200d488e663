//! Removal of a run's iceoryx2 files from `/dev/shm` and the user's iceoryx2 root
//! ([`super::iceoryx2_root`]).
//!
//! iceoryx2 leaves files behind even after a clean exit (the 16-byte
//! `<prefix>…global_mgmt` segment per prefix), and a killed process leaves its segments,
//! service files, node files and event sockets. Every file of a run starts with the run's
//! prefix `ptbc_<runid>_`; node folders under `nodes/` are named by node id only and are removed
//! when they become empty through us. Nothing here ever touches a run that has a live node.

use std::collections::BTreeSet;
use std::fmt;
use std::fs;
use std::io;
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime};

use iceoryx2::prelude::SemanticString;

use super::liveness::{LivenessError, NodeInfo, PeerState, cleanup_dead_nodes, list_nodes};
use super::run::{PREFIX_HEAD, RunError, RunId, run_config};

const SHM_DIR: &str = "/dev/shm";

/// Failures while removing a run's files.
#[derive(Debug, thiserror::Error)]
pub enum CleanupError {
    #[error(transparent)]
    Run(#[from] RunError),
    #[error(transparent)]
    Liveness(#[from] LivenessError),
    #[error("run {run} still has {nodes} alive; refusing to remove its files")]
    RunAlive { run: RunId, nodes: LiveNodes },
    #[error("{op} {path:?} failed: {source}")]
    Io {
        op: &'static str,
        path: PathBuf,
        #[source]
        source: io::Error,
    },
}

/// The nodes that keep a run from being removed, for messages: `node NAME (pid P), …`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LiveNodes(pub Vec<NodeInfo>);

impl fmt::Display for LiveNodes {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(if self.0.len() == 1 { "node " } else { "nodes " })?;
        for (k, n) in self.0.iter().enumerate() {
            if k > 0 {
                f.write_str(", ")?;
            }
            match n.name.as_str() {
                "" => write!(f, "<unnamed, id {}>", n.id)?,
                name => f.write_str(name)?,
            }
            match n.pid {
                Some(pid) => write!(f, " (pid {pid})")?,
                None => f.write_str(" (pid unknown)")?,
            }
            if n.state == PeerState::Inaccessible {
                f.write_str(" [not inspectable by this user]")?;
            }
        }
        Ok(())
    }
}

/// What a removal did. Files and folders count once however they went: iceoryx2's dead-node
/// cleanup removes most of a dead node's files itself, this module the rest.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CleanupReport {
    /// Dead nodes whose resources iceoryx2 itself cleaned up first.
    pub dead_nodes_cleaned: usize,
    /// Files of [`list_run_resources`] (taken before the removal) that are gone afterwards.
    pub removed_files: usize,
    /// Per-node folders of [`list_run_resources`] that are gone afterwards.
    pub removed_dirs: usize,
}

/// What removing a run takes away: its files and the per-node folders (`nodes/<id>/`) that
/// hold them.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RunResources {
    pub files: Vec<PathBuf>,
    pub dirs: Vec<PathBuf>,
}

fn iox_root(run: RunId) -> Result<PathBuf, CleanupError> {
    let cfg = run_config(run)?;
    Ok(PathBuf::from(
        String::from_utf8_lossy(cfg.global.root_path().as_bytes()).into_owned(),
    ))
}

fn io_err<'p>(
    op: &'static str,
    path: &'p Path,
) -> impl FnOnce(io::Error) -> CleanupError + use<'p> {
    move |source| CleanupError::Io {
        op,
        path: path.to_owned(),
        source,
    }
}

/// Entries of `dir`; a missing folder is empty.
fn read_dir(dir: &Path) -> Result<Vec<fs::DirEntry>, CleanupError> {
    match fs::read_dir(dir) {
        Ok(rd) => rd
            .collect::<Result<Vec<_>, _>>()
            .map_err(io_err("reading", dir)),
        Err(e) if e.kind() == io::ErrorKind::NotFound => Ok(Vec::new()),
        Err(e) => Err(io_err("reading", dir)(e)),
    }
}

/// Files under `dir` (recursively) whose name satisfies `keep`.
fn walk(
    dir: &Path,
    keep: &dyn Fn(&str) -> bool,
    out: &mut Vec<PathBuf>,
) -> Result<(), CleanupError> {
    for entry in read_dir(dir)? {
        let path = entry.path();
        let Ok(ft) = entry.file_type() else { continue };
        if ft.is_dir() {
            walk(&path, keep, out)?;
        } else if entry.file_name().to_str().is_some_and(keep) {
            out.push(path);
        }
    }
    Ok(())
}

fn files_matching(root: &Path, keep: &dyn Fn(&str) -> bool) -> Result<Vec<PathBuf>, CleanupError> {
    let mut out = Vec::new();
    for entry in read_dir(Path::new(SHM_DIR))? {
        if entry.file_name().to_str().is_some_and(keep) {
            out.push(entry.path());
        }
    }
    walk(root, keep, &mut out)?;
    out.sort();
    Ok(out)
}

/// All files of `run` under `/dev/shm` and the iceoryx2 root.
pub fn list_run_files(run: RunId) -> Result<Vec<PathBuf>, CleanupError> {
    let prefix = run.prefix();
    files_matching(&iox_root(run)?, &|name| name.starts_with(&prefix))
}

/// Per-node folders (`nodes/<id>/`) among the parents of `files`; never the shared folders.
fn node_dirs<'f>(
    run: RunId,
    files: impl IntoIterator<Item = &'f PathBuf>,
) -> Result<BTreeSet<PathBuf>, CleanupError> {
    let nodes_dir = iox_root(run)?.join("nodes");
    Ok(files
        .into_iter()
        .filter_map(|f| f.parent())
        .filter(|d| d.parent() == Some(nodes_dir.as_path()))
        .map(Path::to_owned)
        .collect())
}

/// What [`remove_run_resources`] would remove now (what `ptbc clean --dry-run` shows).
pub fn list_run_resources(run: RunId) -> Result<RunResources, CleanupError> {
    let files = list_run_files(run)?;
    let dirs = node_dirs(run, &files)?.into_iter().collect();
    Ok(RunResources { files, dirs })
}

fn is_gone(path: &Path) -> bool {
    matches!(fs::symlink_metadata(path), Err(e) if e.kind() == io::ErrorKind::NotFound)
}

/// Removes every file of `run`. Refuses while a node of the run is alive (or cannot be
/// inspected); dead nodes are first cleaned up through iceoryx2 so that shared state of other
/// participants stays consistent.
pub fn remove_run_resources(run: RunId) -> Result<CleanupReport, CleanupError> {
    let live: Vec<NodeInfo> = list_nodes(run)?
        .into_iter()
        .filter(|n| matches!(n.state, PeerState::Alive | PeerState::Inaccessible))
        .collect();
    if !live.is_empty() {
        return Err(CleanupError::RunAlive {
            run,
            nodes: LiveNodes(live),
        });
    }
    // Taken before iceoryx2's dead-node cleanup, which removes most files of a dead node
    // itself: the report counts those too, so that it agrees with the dry run.
    let before = list_run_resources(run)?;
    let dead_nodes_cleaned = cleanup_dead_nodes(run)?.cleaned;
    let mut files: BTreeSet<PathBuf> = before.files.into_iter().collect();
    for file in list_run_files(run)? {
        match fs::remove_file(&file) {
            Ok(()) => {}
            // A concurrent cleaner got there first.
            Err(e) if e.kind() == io::ErrorKind::NotFound => {}
            Err(e) => return Err(io_err("removing", &file)(e)),
        }
        files.insert(file);
    }
    let mut dirs = node_dirs(run, &files)?;
    dirs.extend(before.dirs);
    for dir in &dirs {
        // Fails, harmlessly, on a folder iceoryx2 removed already or that is not empty.
        let _ = fs::remove_dir(dir);
    }
    Ok(CleanupReport {
        dead_nodes_cleaned,
        removed_files: files.iter().filter(|f| is_gone(f)).count(),
        removed_dirs: dirs.iter().filter(|d| is_gone(d)).count(),
    })
}

/// Runs that have files under `/dev/shm` or the iceoryx2 root.
pub fn list_runs() -> Result<Vec<RunId>, CleanupError> {
    let root = iox_root(RunId::from_u64(0))?;
    let files = files_matching(&root, &|name| {
        name.starts_with(PREFIX_HEAD) && RunId::from_file_name(name).is_some()
    })?;
    let mut runs: Vec<RunId> = files
        .iter()
        .filter_map(|p| p.file_name()?.to_str().and_then(RunId::from_file_name))
        .collect();
    runs.sort();
    runs.dedup();
    Ok(runs)
}

fn newest_mtime(files: &[PathBuf]) -> Option<SystemTime> {
    files
        .iter()
        .filter_map(|f| fs::metadata(f).and_then(|m| m.modified()).ok())
        .max()
}

/// Runs with files but without any live node, whose newest file is older than `grace`.
///
/// The grace period protects a run that is just starting: its first files exist before its
/// first node is registered. A node in an undefined state also counts as possibly live.
pub fn list_stale_runs(grace: Duration) -> Result<Vec<RunId>, CleanupError> {
    let now = SystemTime::now();
    let mut stale = Vec::new();
    for run in list_runs()? {
        let possibly_live = list_nodes(run)?.iter().any(|n| n.state != PeerState::Dead);
        if possibly_live {
            continue;
        }
        let files = list_run_files(run)?;
        let fresh =
            newest_mtime(&files).is_some_and(|t| now.duration_since(t).unwrap_or_default() < grace);
        if !fresh {
            stale.push(run);
        }
    }
    Ok(stale)
}

/// Removes the files of every stale run (see [`list_stale_runs`]); returns what was removed.
/// [`remove_run_resources`] re-checks liveness for each run, so a run that came alive in
/// between is left alone.
pub fn clean_stale(grace: Duration) -> Result<Vec<(RunId, CleanupReport)>, CleanupError> {
    let mut out = Vec::new();
    for run in list_stale_runs(grace)? {
        match remove_run_resources(run) {
            Ok(report) => out.push((run, report)),
            Err(CleanupError::RunAlive { .. }) => {}
            Err(e) => return Err(e),
        }
    }
    Ok(out)
}
