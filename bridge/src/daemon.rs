//! `ptbc host`: the daemon of one machine. It listens on a Zenoh endpoint, answers start
//! requests addressed to its name that carry the shared secret (others are refused with a
//! reason and it keeps serving), serves one run at a time on a thread of its own
//! ([`crate::host_side::HostRun`]), and survives a failed run.

use crate::host_side::HostRun;
use crate::wire::{self, StartReply, StartRequest};
use crate::zlink::{self, Session};
use ptbc_runtime::ipc::{self, RunId};
use ptbc_runtime::signals;
use std::path::PathBuf;
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;
use zenoh::Wait;

/// How long setting up a run may take before the launcher is told it failed.
const SETUP_TIMEOUT: Duration = Duration::from_secs(20);

#[derive(Debug)]
pub struct DaemonArgs {
    pub name: String,
    pub listen: Vec<String>,
    pub secret: String,
    pub agent_exe: PathBuf,
}

/// The run being served, if any.
type Current = Arc<Mutex<Option<RunId>>>;

/// Serves runs until SIGINT/SIGTERM.
pub fn serve(args: DaemonArgs) -> anyhow::Result<()> {
    // Leftovers of runs whose processes all died (a daemon killed mid-run) go first.
    match ipc::clean_stale(Duration::ZERO) {
        Ok(cleaned) if !cleaned.is_empty() => {
            eprintln!(
                "ptbc host {}: removed the files of {} dead run(s)",
                args.name,
                cleaned.len()
            );
        }
        Ok(_) => {}
        Err(e) => tracing::warn!("cleaning dead runs: {e}"),
    }
    let session = zlink::open(&args.listen, &[])?;
    let queryable = session
        .declare_queryable(wire::start_key(&args.name))
        .wait()
        .map_err(|e| anyhow::anyhow!("declaring the start queryable: {e}"))?;
    eprintln!(
        "ptbc host {}: listening on {} (pid {})",
        args.name,
        args.listen.join(", "),
        std::process::id()
    );
    let current: Current = Arc::new(Mutex::new(None));
    let mut worker: Option<JoinHandle<()>> = None;
    while signals::received().is_none() {
        let Ok(Some(query)) = queryable.recv_timeout(Duration::from_millis(200)) else {
            continue;
        };
        if worker.as_ref().is_some_and(JoinHandle::is_finished)
            && let Some(w) = worker.take()
        {
            let _ = w.join();
        }
        let bytes = query
            .payload()
            .map(|p| p.to_bytes().into_owned())
            .unwrap_or_default();
        let reply: StartReply = match wire::decode::<StartRequest>(&bytes) {
            Err(e) => Err(e),
            Ok(req) => accept(&args, &session, req, &current, &mut worker),
        };
        if let Err(why) = &reply {
            eprintln!("ptbc host {}: refused a run request: {why}", args.name);
        }
        if let Err(e) = query
            .reply(query.key_expr().clone(), wire::encode(&reply))
            .wait()
        {
            tracing::warn!("answering a start request: {e}");
        }
    }
    eprintln!("ptbc host {}: stopping", args.name);
    if let Some(w) = worker {
        let _ = w.join();
    }
    Ok(())
}

/// Checks a request and starts its run on a thread; the answer comes once the run is set up.
fn accept(
    args: &DaemonArgs,
    session: &Session,
    req: StartRequest,
    current: &Current,
    worker: &mut Option<JoinHandle<()>>,
) -> StartReply {
    if !constant_time_eq(req.secret.as_bytes(), args.secret.as_bytes()) {
        return Err("wrong or missing shared secret".into());
    }
    if req.host != args.name {
        return Err(format!("this is host {}, not {}", args.name, req.host));
    }
    if let Some(run) = *current
        .lock()
        .map_err(|_| "internal lock poisoned".to_string())?
    {
        return Err(format!("busy with run {run}"));
    }
    let run = RunId::from_u64(req.run);
    let (tx, rx) = mpsc::channel::<StartReply>();
    let (session, name, exe, cur) = (
        session.clone(),
        args.name.clone(),
        args.agent_exe.clone(),
        current.clone(),
    );
    if let Ok(mut c) = current.lock() {
        *c = Some(run);
    }
    *worker = Some(std::thread::spawn(move || {
        match HostRun::start(&session, &req, &name, &exe) {
            Ok(hr) => {
                let _ = tx.send(Ok(()));
                eprintln!("ptbc host {name}: run {run}: agents started");
                match hr.serve() {
                    None => eprintln!("ptbc host {name}: run {run}: done"),
                    Some(why) => eprintln!("ptbc host {name}: run {run} failed here: {why}"),
                }
            }
            Err(why) => {
                let _ = ipc::remove_run_resources(run);
                let _ = tx.send(Err(why));
            }
        }
        if let Ok(mut c) = cur.lock() {
            *c = None;
        }
    }));
    rx.recv_timeout(SETUP_TIMEOUT)
        .unwrap_or_else(|_| Err("setting up the run took too long".into()))
}

/// Compares without an early exit, so the time taken says nothing about the secret.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    let mut diff = (a.len() ^ b.len()) as u8 | u8::from(a.len() != b.len());
    for (x, y) in a.iter().zip(b) {
        diff |= x ^ y;
    }
    diff == 0
}

#[cfg(test)]
mod tests {
    #[test]
    fn secrets_compare() {
        assert!(super::constant_time_eq(b"abc", b"abc"));
        assert!(!super::constant_time_eq(b"abc", b"abd"));
        assert!(!super::constant_time_eq(b"abc", b"abcd"));
        assert!(!super::constant_time_eq(b"", b"a"));
    }
}
