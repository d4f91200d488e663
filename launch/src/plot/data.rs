//! Reading a results directory back: metrics.csv, trajectory.csv, scenario.toml and (when the
//! run got that far) summary.json. Nothing else is consulted, so `ptbc plot DIR` works on a
//! copied directory. A run that died mid-write may end in a torn line: such lines are skipped
//! and counted, never guessed.

use anyhow::{Context, Result, anyhow};
use std::collections::BTreeMap;
use std::path::Path;

/// metrics.csv, one entry per grid point.
#[derive(Debug, Default, Clone)]
pub struct Metrics {
    pub t: Vec<f64>,
    pub e_yhat: Vec<f64>,
    pub e_y: Vec<f64>,
    pub observer_error: Vec<f64>,
    pub disturbance_error: Vec<f64>,
    pub control_max: Vec<f64>,
    /// Lines that did not parse (a torn last line of a killed run).
    pub skipped: usize,
}

impl Metrics {
    pub fn len(&self) -> usize {
        self.t.len()
    }

    pub fn is_empty(&self) -> bool {
        self.t.is_empty()
    }
}

fn column(header: &[&str], name: &str, file: &str) -> Result<usize> {
    header
        .iter()
        .position(|h| *h == name)
        .ok_or_else(|| anyhow!("{file}: no column {name:?} in the header"))
}

/// Reads a numeric CSV file: `setup` gets the header and builds the reader's state, `row` gets
/// every line that parses as numbers of the header's width and returns whether it could use it.
/// Returns the state and the number of lines skipped (a line cut short by a crash, say).
fn scan_csv<C>(
    path: &Path,
    setup: impl FnOnce(&[&str]) -> Result<C>,
    mut row: impl FnMut(&mut C, &[f64]) -> bool,
) -> Result<(C, usize)> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines
        .next()
        .ok_or_else(|| anyhow!("{}: empty file", path.display()))?
        .split(',')
        .collect();
    let mut state = setup(&header)?;
    let mut skipped = 0;
    let mut vals: Vec<f64> = Vec::with_capacity(header.len());
    for line in lines {
        vals.clear();
        let ok = line.split(',').all(|v| match v.parse::<f64>() {
            Ok(x) => {
                vals.push(x);
                true
            }
            Err(_) => false,
        });
        if !ok || vals.len() != header.len() || !row(&mut state, &vals) {
            skipped += 1;
        }
    }
    Ok((state, skipped))
}

pub fn read_metrics(path: &Path) -> Result<Metrics> {
    let f = "metrics.csv";
    let setup = |header: &[&str]| -> Result<[usize; 6]> {
        Ok([
            column(header, "t", f)?,
            column(header, "E_yhat", f)?,
            column(header, "E_y", f)?,
            column(header, "observer_error", f)?,
            column(header, "disturbance_error", f)?,
            column(header, "control_max", f)?,
        ])
    };
    let mut m = Metrics::default();
    let (_, skipped) = scan_csv(path, setup, |idx, vals| {
        m.t.push(vals[idx[0]]);
        m.e_yhat.push(vals[idx[1]]);
        m.e_y.push(vals[idx[2]]);
        m.observer_error.push(vals[idx[3]]);
        m.disturbance_error.push(vals[idx[4]]);
        m.control_max.push(vals[idx[5]]);
        true
    })?;
    m.skipped = skipped;
    Ok(m)
}

/// One agent's recorded trajectory: `comp[k][j]` is component k at recording point j.
#[derive(Debug, Default, Clone)]
pub struct AgentTrack {
    pub id: usize,
    /// 1 (V1) or 2 (V2).
    pub group: u8,
    pub t: Vec<f64>,
    pub y: Vec<Vec<f64>>,
    pub yhat: Vec<Vec<f64>>,
    pub u: Vec<Vec<f64>>,
    pub w: Vec<Vec<f64>>,
    pub what: Vec<Vec<f64>>,
}

/// trajectory.csv, split per agent (agents in id order).
#[derive(Debug, Default, Clone)]
pub struct Trajectory {
    pub n: usize,
    pub m: usize,
    pub agents: Vec<AgentTrack>,
    pub skipped: usize,
}

/// Indices of `name_1 .. name_k` in the header.
fn components(header: &[&str], name: &str) -> Vec<usize> {
    let mut out = Vec::new();
    for k in 1.. {
        let col = format!("{name}_{k}");
        match header.iter().position(|h| *h == col) {
            Some(i) => out.push(i),
            None => break,
        }
    }
    out
}

/// Column indices of trajectory.csv.
struct TrajectoryColumns {
    t: usize,
    agent: usize,
    group: usize,
    y: Vec<usize>,
    yhat: Vec<usize>,
    u: Vec<usize>,
    w: Vec<usize>,
    what: Vec<usize>,
}

pub fn read_trajectory(path: &Path) -> Result<Trajectory> {
    let f = "trajectory.csv";
    let setup = |header: &[&str]| -> Result<TrajectoryColumns> {
        let c = TrajectoryColumns {
            t: column(header, "t", f)?,
            agent: column(header, "agent", f)?,
            group: column(header, "group", f)?,
            y: components(header, "y"),
            yhat: components(header, "yhat"),
            u: components(header, "u"),
            w: components(header, "w"),
            what: components(header, "what"),
        };
        let (m, n) = (c.y.len(), c.u.len());
        if m == 0 || n == 0 || c.yhat.len() != m || c.w.len() != n || c.what.len() != n {
            return Err(anyhow!(
                "{}: header does not have y_k, yhat_k, u_k, w_k, what_k columns",
                path.display()
            ));
        }
        Ok(c)
    };
    let mut agents: BTreeMap<usize, AgentTrack> = BTreeMap::new();
    let (c, skipped) = scan_csv(path, setup, |c, vals| {
        let id = vals[c.agent];
        if id < 1.0 || id.fract() != 0.0 {
            return false;
        }
        let id = id as usize;
        let (m, n) = (c.y.len(), c.u.len());
        let a = agents.entry(id).or_insert_with(|| AgentTrack {
            id,
            group: if vals[c.group] == 2.0 { 2 } else { 1 },
            y: vec![Vec::new(); m],
            yhat: vec![Vec::new(); m],
            u: vec![Vec::new(); n],
            w: vec![Vec::new(); n],
            what: vec![Vec::new(); n],
            ..Default::default()
        });
        a.t.push(vals[c.t]);
        for (dst, src) in [
            (&mut a.y, &c.y),
            (&mut a.yhat, &c.yhat),
            (&mut a.u, &c.u),
            (&mut a.w, &c.w),
            (&mut a.what, &c.what),
        ] {
            for (d, &i) in dst.iter_mut().zip(src.iter()) {
                d.push(vals[i]);
            }
        }
        true
    })?;
    Ok(Trajectory {
        n: c.u.len(),
        m: c.y.len(),
        agents: agents.into_values().collect(),
        skipped,
    })
}

/// What the figures need to know about the run besides the series.
#[derive(Debug, Clone)]
pub struct RunInfo {
    pub name: String,
    /// "prescribed" or "asymptotic".
    pub protocol: String,
    /// The prescribed time T (a duration) and t0 + T (an instant).
    pub t_prescribed: f64,
    pub t_star: f64,
    pub t0: f64,
    pub t_end: Option<f64>,
    /// The last grid point before T (summary.json); `None` before the run wrote its summary.
    pub t_minus: Option<f64>,
    /// "completed", "failed", "interrupted", or `None` without summary.json.
    pub status: Option<String>,
    pub reason: Option<String>,
    /// Disturbance onsets after t0 (scenario.toml), in time order, with the agents switched on.
    pub onsets: Vec<(f64, Vec<usize>)>,
    /// Switch instants of the topology inside (t0, t_end) (scenario.toml's `links.edges`
    /// `active` bounds), in time order.
    pub switches: Vec<f64>,
    /// Every sufficient condition of Theorem 1 that fails, in words (summary.json).
    pub failing_conditions: Vec<String>,
    /// `protocol.after_T = "repeat"` (scenario.toml): a new window starts at every t0 + kT.
    pub repeats: bool,
    /// E_ŷ at every window end's T− (summary.json `windows`), in order.
    pub window_e_yhat: Vec<f64>,
}

impl RunInfo {
    pub fn prescribed(&self) -> bool {
        self.protocol != "asymptotic"
    }

    /// The ends t0 + kT of the prescribed-time windows up to t_end: t0 + T alone unless the
    /// windows repeat.
    pub fn window_ends(&self) -> Vec<f64> {
        let mut ends = vec![self.t_star];
        if let (true, Some(t_end)) = (self.repeats && self.t_prescribed > 0.0, self.t_end) {
            ends.extend(
                (2u64..)
                    .map(|k| self.t0 + k as f64 * self.t_prescribed)
                    .take_while(|&t| t <= t_end),
            );
        }
        ends
    }
}

pub fn read_info(dir: &Path) -> Result<RunInfo> {
    let summary: Option<serde_json::Value> = std::fs::read_to_string(dir.join("summary.json"))
        .ok()
        .and_then(|s| serde_json::from_str(&s).ok());
    let file = ptbc_numerics::scenario::read_file(Some(&dir.join("scenario.toml")))
        .ok()
        .map(|(f, _)| f);
    let s_str = |k: &str| {
        summary
            .as_ref()
            .and_then(|s| s.get(k))
            .and_then(|v| v.as_str())
            .map(str::to_string)
    };
    let s_f64 = |k: &str| {
        summary
            .as_ref()
            .and_then(|s| s.get(k))
            .and_then(serde_json::Value::as_f64)
    };
    let failing_conditions = summary
        .as_ref()
        .and_then(|s| s.get("conditions"))
        .and_then(|c| {
            serde_json::from_value::<Vec<ptbc_numerics::conditions::Condition>>(c.clone()).ok()
        })
        .map(|c| c.iter().filter_map(|c| c.failure()).collect())
        .unwrap_or_default();
    let window_e_yhat = summary
        .as_ref()
        .and_then(|s| s.get("windows"))
        .and_then(|w| {
            serde_json::from_value::<Vec<ptbc_numerics::results::WindowEnd>>(w.clone()).ok()
        })
        .map(|w| w.iter().map(|w| w.e_yhat).collect())
        .unwrap_or_default();
    let info = match &file {
        Some(f) => RunInfo {
            name: f.name.clone(),
            protocol: f.protocol.kind.as_str().to_string(),
            t_prescribed: f.protocol.t_prescribed,
            t_star: f.protocol.t0 + f.protocol.t_prescribed,
            t0: f.protocol.t0,
            t_end: Some(f.solver.t_end),
            t_minus: s_f64("t_minus"),
            status: s_str("status"),
            reason: s_str("reason"),
            onsets: onsets(f),
            switches: switches(f),
            failing_conditions,
            repeats: f.protocol.kind == ptbc_numerics::scenario::ProtocolKind::Prescribed
                && f.protocol.after_t.as_deref()
                    == Some(ptbc_numerics::scenario::AfterT::Repeat.as_str()),
            window_e_yhat,
        },
        None => {
            let t_star = s_f64("t_prescribed").ok_or_else(|| {
                anyhow!(
                    "{}: neither a readable scenario.toml nor summary.json",
                    dir.display()
                )
            })?;
            RunInfo {
                name: s_str("scenario").unwrap_or_else(|| "unnamed".into()),
                protocol: s_str("protocol").unwrap_or_else(|| "prescribed".into()),
                t_prescribed: t_star,
                t_star,
                t0: 0.0,
                t_end: s_f64("t_reached"),
                t_minus: s_f64("t_minus"),
                status: s_str("status"),
                reason: s_str("reason"),
                onsets: Vec::new(),
                switches: Vec::new(),
                failing_conditions,
                repeats: false,
                window_e_yhat,
            }
        }
    };
    Ok(info)
}

/// The bounds of every `active` interval strictly inside (t0, t_end), sorted, each once.
fn switches(f: &ptbc_numerics::scenario::ScenarioFile) -> Vec<f64> {
    let (t0, t_end) = (f.protocol.t0, f.solver.t_end);
    let mut at: Vec<f64> = f
        .links
        .iter()
        .flat_map(|l| &l.edges)
        .filter_map(|e| e.active.as_ref())
        .flatten()
        .flatten()
        .copied()
        .filter(|&t| t > t0 && t < t_end)
        .collect();
    at.sort_by(f64::total_cmp);
    at.dedup();
    at
}

/// The instants after t0 at which σ switches on, each with its agents.
fn onsets(f: &ptbc_numerics::scenario::ScenarioFile) -> Vec<(f64, Vec<usize>)> {
    let mut at: Vec<(f64, Vec<usize>)> = Vec::new();
    for a in &f.disturbance.agents {
        let Some(t) = a
            .onset
            .filter(|&t| a.sigma != Some(false) && t > f.protocol.t0)
        else {
            continue;
        };
        match at.iter_mut().find(|(u, _)| *u == t) {
            Some((_, ids)) => ids.push(a.id),
            None => at.push((t, vec![a.id])),
        }
    }
    at.sort_by(|a, b| a.0.total_cmp(&b.0));
    for (_, ids) in &mut at {
        ids.sort_unstable();
    }
    at
}
