//! Placement of a run's agents on several hosts: the hosts file of `ptbc run --hosts FILE`.
//!
//! A TOML file, kept apart from the scenario so that a scenario runs unchanged on any placement:
//!
//! ```toml
//! secret_file = "ptbc.secret"   # optional (relative to this file); else $PTBC_HOST_SECRET
//!
//! [[host]]
//! name = "A"
//! launcher = true                # the host `ptbc run` runs on: coordinator and launcher
//! agents = ["1-5"]
//!
//! [[host]]
//! name = "B"
//! endpoints = ["tcp/10.0.0.2:7447"]   # where `ptbc host --name B` listens
//! agents = [6, 7, "8-10"]
//! ```
//!
//! Every agent 1..=N is placed on exactly one host; exactly one host is the launcher's. The
//! module only reads and validates; the bridge (`ptbc-host`) acts on it. Errors are one line
//! naming the file, the host and the field.

use serde::Deserialize;
use std::path::{Path, PathBuf};

/// Environment variable holding the run's shared secret (launcher and `ptbc host`).
pub const SECRET_ENV: &str = "PTBC_HOST_SECRET";

/// A validated hosts file for a run of `n` agents.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Placement {
    pub hosts: Vec<Host>,
    /// Index into `hosts` of the launcher's host.
    pub launcher: usize,
    /// Per agent (0-based): the index into `hosts` of the host it runs on.
    pub host_of: Vec<usize>,
    /// The secret file named by the hosts file, resolved against the file's folder.
    pub secret_file: Option<PathBuf>,
}

/// One host of a [`Placement`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Host {
    pub name: String,
    /// Zenoh endpoints of the host's daemon (`tcp/ADDR:PORT`); none for the launcher's host.
    pub endpoints: Vec<String>,
    /// Its agents, 0-based, ascending.
    pub agents: Vec<u32>,
}

/// A hosts file that cannot be used; the message is one line naming file, host and field.
#[derive(Debug, thiserror::Error)]
#[error("hosts file {file}: {message}")]
pub struct HostsError {
    pub file: String,
    pub message: String,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileForm {
    secret_file: Option<PathBuf>,
    #[serde(default)]
    host: Vec<HostForm>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct HostForm {
    name: String,
    #[serde(default)]
    launcher: bool,
    #[serde(default)]
    endpoints: Vec<String>,
    agents: Vec<AgentItem>,
}

#[derive(Debug, Deserialize)]
#[serde(untagged)]
enum AgentItem {
    One(i64),
    Range(String),
}

impl Placement {
    /// Reads and validates `path` for a run of `n` agents.
    pub fn read(path: &Path, n: usize) -> Result<Self, HostsError> {
        let text = std::fs::read_to_string(path).map_err(|e| HostsError {
            file: path.display().to_string(),
            message: format!("cannot read it: {e}"),
        })?;
        let mut p = Self::parse(&text, n).map_err(|message| HostsError {
            file: path.display().to_string(),
            message,
        })?;
        if let Some(secret) = &p.secret_file
            && secret.is_relative()
        {
            let dir = path.parent().unwrap_or(Path::new("."));
            p.secret_file = Some(dir.join(secret));
        }
        Ok(p)
    }

    /// Validates the text of a hosts file; `Err` is the message without the file name.
    pub fn parse(text: &str, n: usize) -> Result<Self, String> {
        let form: FileForm =
            toml::from_str(text).map_err(|e| e.message().replace('\n', " ").to_string())?;
        if form.host.len() < 2 {
            return Err(format!(
                "needs at least two [[host]] entries (has {}); without --hosts everything runs here",
                form.host.len()
            ));
        }
        let mut hosts = Vec::with_capacity(form.host.len());
        let mut host_of = vec![usize::MAX; n];
        let mut launcher = None;
        for (h, f) in form.host.into_iter().enumerate() {
            let host = check_host(h, f, n, &mut host_of, &hosts, &mut launcher)?;
            hosts.push(host);
        }
        let launcher = launcher.ok_or("no host has `launcher = true`")?;
        if let Some(i) = host_of.iter().position(|&h| h == usize::MAX) {
            return Err(format!("agent {} is placed on no host", i + 1));
        }
        Ok(Self {
            hosts,
            launcher,
            host_of,
            secret_file: form.secret_file,
        })
    }

    /// The hosts other than the launcher's, with their indices.
    pub fn remotes(&self) -> impl Iterator<Item = (usize, &Host)> {
        self.hosts
            .iter()
            .enumerate()
            .filter(move |(i, _)| *i != self.launcher)
    }

    /// The agents (0-based) that run on the launcher's host.
    pub fn local_agents(&self) -> &[u32] {
        &self.hosts[self.launcher].agents
    }

    /// The run's shared secret: `$PTBC_HOST_SECRET` if set, else the hosts file's `secret_file`
    /// (surrounding white space removed).
    pub fn secret(&self) -> Result<String, String> {
        read_secret(self.secret_file.as_deref())
    }
}

/// The shared secret from `$PTBC_HOST_SECRET` or else `file`; empty is refused.
pub fn read_secret(file: Option<&Path>) -> Result<String, String> {
    let secret = match (std::env::var(SECRET_ENV), file) {
        (Ok(s), _) => s,
        (Err(_), Some(f)) => {
            std::fs::read_to_string(f).map_err(|e| format!("secret file {}: {e}", f.display()))?
        }
        (Err(_), None) => {
            return Err(format!(
                "no shared secret: set {SECRET_ENV} or give a secret file"
            ));
        }
    };
    let secret = secret.trim().to_owned();
    if secret.is_empty() {
        return Err("the shared secret is empty".into());
    }
    Ok(secret)
}

fn check_host(
    h: usize,
    f: HostForm,
    n: usize,
    host_of: &mut [usize],
    earlier: &[Host],
    launcher: &mut Option<usize>,
) -> Result<Host, String> {
    let name = f.name.trim().to_owned();
    let valid = !name.is_empty()
        && name.len() <= 64
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_');
    if !valid {
        return Err(format!(
            "host {}: name {:?} must be 1 to 64 letters, digits, '-' or '_'",
            h + 1,
            f.name
        ));
    }
    if earlier.iter().any(|e| e.name == name) {
        return Err(format!("host {name:?}: name: listed twice"));
    }
    if f.launcher {
        if let Some(l) = *launcher {
            return Err(format!(
                "host {name:?}: launcher: host {:?} is the launcher's already",
                earlier[l].name
            ));
        }
        *launcher = Some(h);
    } else if f.endpoints.is_empty() {
        return Err(format!(
            "host {name:?}: endpoints: a host other than the launcher's needs at least one (e.g. \"tcp/10.0.0.2:7447\")"
        ));
    }
    for ep in &f.endpoints {
        check_endpoint(ep).map_err(|why| format!("host {name:?}: endpoints: {ep:?} {why}"))?;
    }
    let mut agents = Vec::new();
    for item in &f.agents {
        let (lo, hi) =
            agent_range(item, n).map_err(|why| format!("host {name:?}: agents: {why}"))?;
        for a in lo..=hi {
            let slot = &mut host_of[a - 1];
            if *slot != usize::MAX {
                let other = earlier
                    .get(*slot)
                    .map_or(name.as_str(), |e| e.name.as_str());
                return Err(format!(
                    "host {name:?}: agents: agent {a} is placed on host {other:?} already"
                ));
            }
            *slot = h;
            agents.push((a - 1) as u32);
        }
    }
    if agents.is_empty() && !f.launcher {
        return Err(format!("host {name:?}: agents: the list is empty"));
    }
    agents.sort_unstable();
    Ok(Host {
        name,
        endpoints: f.endpoints,
        agents,
    })
}

/// `tcp/HOST:PORT` (or `tls/…`, `udp/…`): the protocol and a port are checked here; the rest
/// is Zenoh's to judge.
fn check_endpoint(ep: &str) -> Result<(), &'static str> {
    let (proto, addr) = ep.split_once('/').ok_or("is not PROTO/ADDRESS:PORT")?;
    if !matches!(proto, "tcp" | "tls" | "udp" | "quic") {
        return Err("has an unknown protocol (tcp, tls, udp or quic)");
    }
    let port = addr.rsplit_once(':').map(|(_, p)| p).unwrap_or("");
    let port = port.split(['#', '?']).next().unwrap_or("");
    if port.parse::<u16>().is_err() {
        return Err("has no port (ADDRESS:PORT)");
    }
    Ok(())
}

/// One list item as an inclusive 1-based range.
fn agent_range(item: &AgentItem, n: usize) -> Result<(usize, usize), String> {
    let in_range = |a: i64| -> Result<usize, String> {
        usize::try_from(a)
            .ok()
            .filter(|&a| (1..=n).contains(&a))
            .ok_or_else(|| format!("agent {a} is out of range 1..={n}"))
    };
    match item {
        AgentItem::One(a) => in_range(*a).map(|a| (a, a)),
        AgentItem::Range(s) => {
            let bad = || format!("{s:?} is not an agent number or a range like \"1-5\"");
            let (lo, hi) = match s.split_once('-') {
                Some((lo, hi)) => (lo.trim(), hi.trim()),
                None => (s.trim(), s.trim()),
            };
            let lo = lo.parse::<i64>().map_err(|_| bad())?;
            let hi = hi.parse::<i64>().map_err(|_| bad())?;
            let (lo, hi) = (in_range(lo)?, in_range(hi)?);
            if lo > hi {
                return Err(format!("{s:?} is an empty range"));
            }
            Ok((lo, hi))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const TWO: &str = r#"
[[host]]
name = "A"
launcher = true
agents = ["1-5"]
[[host]]
name = "B"
endpoints = ["tcp/10.0.0.2:7447"]
agents = [6, 7, "8-10"]
"#;

    #[test]
    fn a_valid_split() {
        let p = Placement::parse(TWO, 10).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(p.launcher, 0);
        assert_eq!(p.local_agents(), &[0, 1, 2, 3, 4]);
        assert_eq!(p.hosts[1].agents, vec![5, 6, 7, 8, 9]);
        assert_eq!(p.host_of[7], 1);
        assert_eq!(p.remotes().count(), 1);
    }

    fn err(text: &str, n: usize) -> String {
        Placement::parse(text, n).err().unwrap_or_default()
    }

    #[test]
    fn errors_name_host_and_field() {
        assert_eq!(
            err(TWO, 9),
            "host \"B\": agents: agent 10 is out of range 1..=9"
        );
        assert_eq!(err(TWO, 11), "agent 11 is placed on no host");
        let twice = TWO.replace("[6, 7,", "[5, 7,");
        assert_eq!(
            err(&twice, 10),
            "host \"B\": agents: agent 5 is placed on host \"A\" already"
        );
        let no_ep = TWO.replace("endpoints = [\"tcp/10.0.0.2:7447\"]", "");
        assert!(err(&no_ep, 10).starts_with("host \"B\": endpoints: a host other"));
        let bad_ep = TWO.replace("tcp/10.0.0.2:7447", "tcp/10.0.0.2");
        assert!(err(&bad_ep, 10).contains("has no port"));
        let no_launcher = TWO.replace("launcher = true", "endpoints = [\"tcp/1.2.3.4:1\"]");
        assert_eq!(err(&no_launcher, 10), "no host has `launcher = true`");
        let unknown = TWO.replace("launcher = true", "launcher = true\nport = 3");
        assert!(err(&unknown, 10).contains("unknown field `port`"));
        let range = TWO.replace("\"8-10\"", "\"10-8\"");
        assert!(err(&range, 10).contains("\"10-8\" is an empty range"));
    }
}
