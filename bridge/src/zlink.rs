//! The bridge's Zenoh session: opening it (peer mode, no multicast scouting: hosts are found
//! by the endpoints of the hosts file only), numbered publishers, and the inbox every message
//! of a run lands in.

use crate::wire::{self, Body, Frame, SeqCheck};
use ptbc_runtime::ipc::RunId;
use std::collections::HashSet;
use std::sync::mpsc::{Receiver, RecvTimeoutError, Sender, channel};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;
use zenoh::Wait;
use zenoh::qos::CongestionControl;

pub use zenoh::Session;

/// Failures of the Zenoh side, one line each.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    #[error("Zenoh config {key}: {message}")]
    Config { key: &'static str, message: String },
    #[error("opening the Zenoh session: {0}")]
    Open(String),
    #[error("Zenoh {what} on {key}: {message}")]
    Declare {
        what: &'static str,
        key: String,
        message: String,
    },
    #[error("Zenoh put on {key}: {message}")]
    Put { key: String, message: String },
}

fn json_list(items: &[String]) -> String {
    let quoted: Vec<String> = items.iter().map(|s| format!("{s:?}")).collect();
    format!("[{}]", quoted.join(","))
}

/// A peer session listening on `listen` and connecting to `connect`.
pub fn open(listen: &[String], connect: &[String]) -> Result<Session, LinkError> {
    let mut c = zenoh::Config::default();
    let mut set = |key: &'static str, value: String| {
        c.insert_json5(key, &value).map_err(|e| LinkError::Config {
            key,
            message: e.to_string(),
        })
    };
    set("mode", "\"peer\"".into())?;
    set("scouting/multicast/enabled", "false".into())?;
    set("listen/endpoints", json_list(listen))?;
    set("connect/endpoints", json_list(connect))?;
    // A host that is not up yet is retried in the background; the start request's timeout
    // bounds the wait.
    set("connect/timeout_ms", "-1".into())?;
    zenoh::open(c)
        .wait()
        .map_err(|e| LinkError::Open(e.to_string()))
}

/// A publisher that numbers its messages; blocking congestion control (never drops) and no
/// batching (latency over throughput: a lock-step round waits for each message).
#[derive(Debug)]
pub struct Outlet {
    key: String,
    publisher: zenoh::pubsub::Publisher<'static>,
    seq: u64,
}

impl Outlet {
    pub fn declare(session: &Session, key: String) -> Result<Self, LinkError> {
        let publisher = session
            .declare_publisher(key.clone())
            .congestion_control(CongestionControl::Block)
            .express(true)
            .wait()
            .map_err(|e| LinkError::Declare {
                what: "publisher",
                key: key.clone(),
                message: e.to_string(),
            })?;
        Ok(Self {
            key,
            publisher,
            seq: 0,
        })
    }

    pub fn send(&mut self, body: Body) -> Result<(), LinkError> {
        let frame = Frame {
            seq: self.seq,
            body,
        };
        self.publisher
            .put(wire::encode(&frame))
            .wait()
            .map_err(|e| LinkError::Put {
                key: self.key.clone(),
                message: e.to_string(),
            })?;
        self.seq += 1;
        Ok(())
    }
}

/// One message received: its key and frame, checked for order.
pub type Inbound = (String, Body);

/// Every message on `keys` (key expressions), decoded and checked in order ([`SeqCheck`]); a bad
/// message or a gap arrives as `Err`.
#[derive(Debug)]
pub struct Inbox {
    rx: Receiver<Result<Inbound, String>>,
    _subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
}

impl Inbox {
    pub fn declare(session: &Session, keys: &[String]) -> Result<Self, LinkError> {
        let (tx, rx): (Sender<Result<Inbound, String>>, _) = channel();
        let mut subscribers = Vec::with_capacity(keys.len());
        for keys in keys {
            let tx = tx.clone();
            let mut seqs = SeqCheck::default();
            let subscriber = session
                .declare_subscriber(keys.clone())
                .callback_mut(move |sample| {
                    let key = sample.key_expr().as_str().to_owned();
                    let bytes = sample.payload().to_bytes();
                    let msg = wire::decode::<Frame>(&bytes)
                        .map_err(|e| format!("Zenoh stream {key}: {e}"))
                        .and_then(|f| seqs.check(&key, f.seq).map(|()| (key, f.body)));
                    let _ = tx.send(msg);
                })
                .wait()
                .map_err(|e| LinkError::Declare {
                    what: "subscriber",
                    key: keys.clone(),
                    message: e.to_string(),
                })?;
            subscribers.push(subscriber);
        }
        Ok(Self {
            rx,
            _subscribers: subscribers,
        })
    }

    /// The next message, waiting at most `timeout`; `Ok(None)` when none came.
    pub fn next(&self, timeout: Duration) -> Result<Option<Inbound>, String> {
        let got = if timeout.is_zero() {
            self.rx.try_recv().map_err(|e| match e {
                std::sync::mpsc::TryRecvError::Empty => RecvTimeoutError::Timeout,
                std::sync::mpsc::TryRecvError::Disconnected => RecvTimeoutError::Disconnected,
            })
        } else {
            self.rx.recv_timeout(timeout)
        };
        match got {
            Ok(m) => m.map(Some),
            Err(RecvTimeoutError::Timeout) => Ok(None),
            Err(RecvTimeoutError::Disconnected) => Err("the Zenoh subscriber has gone".into()),
        }
    }
}

/// This side's liveliness token for run `run` (declare it after the [`Inbox`]) and the tokens
/// of the others seen so far.
#[derive(Debug)]
pub struct Listening {
    seen: Arc<Mutex<HashSet<String>>>,
    _token: zenoh::liveliness::LivelinessToken,
    _subscriber: zenoh::pubsub::Subscriber<()>,
}

impl Listening {
    pub fn declare(session: &Session, run: RunId, me: &str) -> Result<Self, LinkError> {
        let key = wire::listening_key(run, me);
        fn declare(what: &'static str, key: &str) -> impl FnOnce(zenoh::Error) -> LinkError {
            let key = key.to_owned();
            move |e| LinkError::Declare {
                what,
                key,
                message: e.to_string(),
            }
        }
        let token = session
            .liveliness()
            .declare_token(key.clone())
            .wait()
            .map_err(declare("liveliness token", &key))?;
        let seen = Arc::new(Mutex::new(HashSet::new()));
        let keys = wire::listening_keys(run);
        let prefix = keys.trim_end_matches('*').to_owned();
        let note = {
            let (seen, prefix) = (seen.clone(), prefix.clone());
            move |key: &str, put: bool| {
                let Some(host) = key.strip_prefix(&prefix) else {
                    return;
                };
                let mut seen = seen.lock().unwrap_or_else(PoisonError::into_inner);
                if put {
                    seen.insert(host.to_owned());
                } else {
                    seen.remove(host);
                }
            }
        };
        // Tokens to come, from the subscriber; tokens already there, from a query whose replies
        // arrive in the background (a subscriber with history would block its declaration
        // until every peer's final reply, seconds when one is slow to answer).
        let on_sample = note.clone();
        let subscriber = session
            .liveliness()
            .declare_subscriber(keys.clone())
            .callback(move |sample| {
                let put = sample.kind() == zenoh::sample::SampleKind::Put;
                on_sample(sample.key_expr().as_str(), put);
            })
            .wait()
            .map_err(declare("liveliness subscriber", &keys))?;
        session
            .liveliness()
            .get(keys.clone())
            .callback(move |reply| {
                if let Ok(sample) = reply.result() {
                    note(sample.key_expr().as_str(), true);
                }
            })
            .wait()
            .map_err(declare("liveliness query", &keys))?;
        Ok(Self {
            seen,
            _token: token,
            _subscriber: subscriber,
        })
    }

    /// Those of `hosts` whose token has not been seen.
    pub fn missing<'h>(&self, hosts: &'h [String]) -> Vec<&'h str> {
        let seen = self.seen.lock().unwrap_or_else(PoisonError::into_inner);
        hosts
            .iter()
            .filter(|h| !seen.contains(h.as_str()))
            .map(String::as_str)
            .collect()
    }
}
