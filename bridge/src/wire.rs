//! What crosses hosts: the Zenoh key expressions of a run and the messages on them, bincode
//! encoded. Every stream (one key, one publisher) numbers its messages; the receiving side
//! checks the numbers ([`SeqCheck`]), so a gap or a reordering is an error, never used.
//!
//! | key                               | from → to                  | body                               |
//! |-----------------------------------|----------------------------|------------------------------------|
//! | `ptbc/host/<name>/start`          | launcher → host (query)    | [`StartRequest`] → [`StartReply`]  |
//! | `ptbc/run/<run>/clock`            | launcher → hosts           | [`Body::Clock`]                    |
//! | `ptbc/run/<run>/xhat/<i>`         | agent i's host → the others| [`Body::Xhat`]                     |
//! | `ptbc/run/<run>/telemetry/<i>`    | agent i's host → launcher  | [`Body::Telemetry`]                |
//! | `ptbc/run/<run>/host/<name>`      | host → launcher            | `Ready`, `Abort`, `Heartbeat`, `Done` |
//! | `ptbc/run/<run>/launcher`         | launcher → hosts           | `Heartbeat`, `Stop`                |
//! | `ptbc/listening/<run>/<name>`     | liveliness token           | a host's subscribers are declared  |
//!
//! Each side subscribes only to what it reads: a host to the clock, the launcher's stream and
//! the estimates of the remote agents its agents read; the launcher to the hosts' streams, the
//! telemetry and the estimates its agents read. A stream that another
//! host joined late would look like a gap there: it never subscribes to one it does not read.

use ptbc_runtime::ipc::{ClockSample, RunId};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;

/// The key a host daemon named `host` answers start requests on.
pub fn start_key(host: &str) -> String {
    format!("ptbc/host/{host}/start")
}

/// The streams of every host of run `run` (readiness, aborts, heartbeats, done).
pub fn host_keys(run: RunId) -> String {
    format!("ptbc/run/{run}/host/*")
}

/// The telemetry of every agent of run `run`.
pub fn telemetry_keys(run: RunId) -> String {
    format!("ptbc/run/{run}/telemetry/*")
}

pub fn clock_key(run: RunId) -> String {
    format!("ptbc/run/{run}/clock")
}

pub fn xhat_key(run: RunId, agent: u32) -> String {
    format!("ptbc/run/{run}/xhat/{agent}")
}

pub fn telemetry_key(run: RunId, agent: u32) -> String {
    format!("ptbc/run/{run}/telemetry/{agent}")
}

pub fn host_key(run: RunId, host: &str) -> String {
    format!("ptbc/run/{run}/host/{host}")
}

pub fn launcher_key(run: RunId) -> String {
    format!("ptbc/run/{run}/launcher")
}

/// The liveliness token a host (or the launcher) of run `run` declares once its subscribers
/// are: a host that sees the token of another also has that one's subscriptions (Zenoh sends a
/// session's declarations over a link in order), so what it publishes next reaches it. Not
/// under `ptbc/run/`: a token is not a message of a stream.
pub fn listening_key(run: RunId, host: &str) -> String {
    format!("ptbc/listening/{run}/{host}")
}

/// The tokens of every host of run `run`.
pub fn listening_keys(run: RunId) -> String {
    format!("ptbc/listening/{run}/*")
}

/// One message of a stream: its number and what it carries.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Frame {
    pub seq: u64,
    pub body: Body,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Body {
    /// A clock entry ([`ClockSample`] field by field).
    Clock {
        step: u64,
        kind: u32,
        t: f64,
        h: f64,
        c: [f64; 3],
        g: [f64; 3],
    },
    Xhat {
        step: u64,
        stage: u32,
        values: Vec<f64>,
    },
    Telemetry {
        step: u64,
        status: u32,
        values: Vec<f64>,
    },
    /// Agent `agent` (0-based) has its ports and waits for step 0.
    Ready {
        agent: u32,
    },
    /// Agent `agent` gave up (`code` as on `control`) or its process ended early.
    Abort {
        agent: u32,
        step: u64,
        code: u32,
    },
    Heartbeat,
    /// The host's part of the run is over: all its agents have exited; `failed` says why not
    /// cleanly.
    Done {
        failed: Option<String>,
    },
    /// The launcher ends the run (it failed or was interrupted there).
    Stop {
        reason: String,
    },
}

impl Body {
    pub fn clock(s: &ClockSample) -> Self {
        Self::Clock {
            step: s.step,
            kind: s.kind,
            t: s.t,
            h: s.h,
            c: s.c,
            g: s.g,
        }
    }
}

/// The [`ClockSample`] of a [`Body::Clock`].
pub fn clock_sample(step: u64, kind: u32, t: f64, h: f64, c: [f64; 3], g: [f64; 3]) -> ClockSample {
    ClockSample {
        step,
        kind,
        _reserved: 0,
        t,
        h,
        c,
        g,
    }
}

/// How the agents of a host wait (the launcher's `--wait`, `--spin-us`), as data: the host
/// builds the agents' command line itself.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum WireWait {
    Block,
    SpinBlock { spin_us: u64 },
    Yield,
}

/// What the launcher asks of a host daemon.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StartRequest {
    /// The run's shared secret; the daemon refuses a request without the one it was given.
    pub secret: String,
    pub run: u64,
    /// The name the request is addressed to (the daemon's `--name`).
    pub host: String,
    pub n_agents: u32,
    /// Host index of every agent (0-based agent order) and the hosts' names.
    pub host_of: Vec<u32>,
    pub host_names: Vec<String>,
    /// Each of this host's agents with its bootstrap, bincode as the coordinator sent it.
    pub boots: Vec<(u32, Vec<u8>)>,
    pub wait: WireWait,
    /// Stall timeout of the agents and the launcher's progress timeout, for the host's own
    /// watch of the launcher.
    pub link_timeout_ms: u64,
}

/// A daemon's answer: `Err` says why it refused.
pub type StartReply = Result<(), String>;

/// bincode with the standard configuration, as everywhere in ptbc.
pub fn encode<T: Serialize>(value: &T) -> Vec<u8> {
    // Encoding plain data into a Vec cannot fail; an empty message would fail at the reader.
    bincode::serde::encode_to_vec(value, bincode::config::standard()).unwrap_or_default()
}

pub fn decode<T: serde::de::DeserializeOwned>(bytes: &[u8]) -> Result<T, String> {
    bincode::serde::decode_from_slice(bytes, bincode::config::standard())
        .map(|(v, _)| v)
        .map_err(|e| format!("undecodable message: {e}"))
}

/// Expected next number per key.
#[derive(Debug, Default)]
pub struct SeqCheck {
    next: HashMap<String, u64>,
}

impl SeqCheck {
    /// `Err` unless `seq` is the next number on `key` (the first number on a key is 0).
    pub fn check(&mut self, key: &str, seq: u64) -> Result<(), String> {
        let next = self.next.entry(key.to_owned()).or_insert(0);
        if seq != *next {
            return Err(format!(
                "Zenoh stream {key}: expected message {next}, got {seq} (lost or reordered)"
            ));
        }
        *next += 1;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_round_trip_and_gaps_are_errors() {
        let f = Frame {
            seq: 3,
            body: Body::Xhat {
                step: 7,
                stage: 2,
                values: vec![1.0, -0.0, f64::MIN_POSITIVE],
            },
        };
        let back: Frame = decode(&encode(&f)).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(back, f);
        let mut s = SeqCheck::default();
        assert!(s.check("k", 0).is_ok());
        assert!(s.check("k", 1).is_ok());
        assert!(s.check("k", 3).is_err());
        assert!(s.check("j", 1).is_err());
    }
}
