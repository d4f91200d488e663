//! Validation of `[links]` (docs/model.md §10.1, §11.1) into the run's [`LinkModel`]: the
//! defaults, the per-sender sample periods and the per-edge and per-direction overrides, each
//! setting resolved per directed link (from/to entry, else the edge's `between` entry, else the
//! default). Every error names the key and the agent, edge or link.

use super::checks::{agent_entry, agent_index};
use super::error::{ScenarioErrorKind, invalid};
use super::file::{LinkEdge, LinksSection, NetworkSection, ProtocolKind};
use super::model::{Protocol, Solver, pre_t_gap};
use crate::links::{ActiveIntervals, Direction, EdgeLinks, LinkModel, LinkTiming, Skipped};
use std::collections::HashMap;

/// The time frame of the run as the link model sees it: the skipped interval (T⁻, t0 + T) only
/// for a prescribed run that reaches T⁻, as the clock has it.
pub(super) fn link_timing(p: &Protocol, s: &Solver) -> LinkTiming {
    let reaches_t_minus = s.t_end >= p.t_star() - pre_t_gap(p, s);
    LinkTiming {
        t0: p.t0,
        t_end: s.t_end,
        skipped: (p.kind == ProtocolKind::Prescribed && reaches_t_minus)
            .then(|| Skipped::prescribed(p.t0, p.t_prescribed, s.tau_max)),
    }
}

/// A setting of one directed link and the key it came from.
#[derive(Clone)]
struct Setting {
    value: f64,
    field: String,
}

/// The per-direction settings of one edge, in the orientation of `[network].edges`.
#[derive(Clone)]
struct EdgeSettings {
    /// [forward, backward] × [delay, loss].
    dirs: [[Setting; 2]; 2],
    active: Option<ActiveIntervals>,
    /// Which `links.edges` entries set this edge (`between`) and each direction (`from`/`to`).
    between_entry: Option<usize>,
    direction_entry: [Option<usize>; 2],
}

/// The link model of the scenario; a scenario without `[links]` has continuous links that
/// always exist (§§1–9 exactly).
pub(super) fn validate_links(
    links: Option<&LinksSection>,
    net: &NetworkSection,
    default_seed: u64,
    p: &Protocol,
    s: &Solver,
) -> Result<LinkModel, ScenarioErrorKind> {
    let timing = link_timing(p, s);
    let empty = LinksSection::default();
    let sec = links.unwrap_or(&empty);
    let n_agents = net.agents;
    let periods = sample_periods(sec, n_agents, &timing)?;
    for (name, v) in [("links.delay", sec.delay), ("links.loss", sec.loss)] {
        check_setting(name, v, name == "links.loss")?;
    }
    let default = |name: &str, value| Setting {
        value,
        field: format!("links.{name}"),
    };
    let base = [default("delay", sec.delay), default("loss", sec.loss)];
    let mut edges: Vec<EdgeSettings> = net
        .edges
        .iter()
        .map(|_| EdgeSettings {
            dirs: [base.clone(), base.clone()],
            active: None,
            between_entry: None,
            direction_entry: [None, None],
        })
        .collect();
    let index: HashMap<(usize, usize), usize> = net
        .edges
        .iter()
        .enumerate()
        .map(|(e, spec)| {
            // 0-based, as `apply_edge_entry` looks them up; network validation checked the ids.
            let [a, b] = spec.between.map(|id| id.wrapping_sub(1));
            ((a.min(b), a.max(b)), e)
        })
        .collect();
    // `between` entries first, so that a from/to entry overrides them whatever the file order.
    for pass in [true, false] {
        for (k, entry) in sec.edges.iter().enumerate() {
            if entry.between.is_some() == pass {
                apply_edge_entry(k, entry, net, &index, &timing, &mut edges)?;
            }
        }
    }
    let mut out = Vec::with_capacity(net.edges.len());
    for (e, spec) in net.edges.iter().enumerate() {
        let [a, b] = [spec.between[0] - 1, spec.between[1] - 1];
        let settings = &edges[e];
        for (d, sender) in [(0, a), (1, b)] {
            if periods[sender] > 0.0 {
                continue;
            }
            for Setting { value, field } in &settings.dirs[d] {
                if *value > 0.0 {
                    let receiver = if d == 0 { b } else { a };
                    return Err(invalid(
                        field.clone(),
                        format!(
                            "{value} on the link {} → {} needs a sampled sender, but agent {} \
                             has sample_period = 0 (continuous); give it links.sample_period or \
                             a links.agents entry",
                            sender + 1,
                            receiver + 1,
                            sender + 1
                        ),
                    ));
                }
            }
        }
        let dir = |d: usize| Direction {
            delay: settings.dirs[d][0].value,
            loss: settings.dirs[d][1].value,
        };
        out.push(EdgeLinks {
            between: [a, b],
            forward: dir(0),
            backward: dir(1),
            active: settings.active.clone(),
        });
    }
    let seed = sec.seed.unwrap_or(default_seed);
    LinkModel::new(timing, seed, periods, out).map_err(|e| invalid("links", e.to_string()))
}

/// Ts of every agent: the default, or its `links.agents` entry.
fn sample_periods(
    sec: &LinksSection,
    n_agents: usize,
    timing: &LinkTiming,
) -> Result<Vec<f64>, ScenarioErrorKind> {
    check_period("links.sample_period", sec.sample_period, timing)?;
    let mut periods = vec![sec.sample_period; n_agents];
    let mut seen: Vec<Option<usize>> = vec![None; n_agents];
    for (k, entry) in sec.agents.iter().enumerate() {
        let i = agent_entry(
            "links.agents",
            k,
            entry.id,
            &mut seen,
            "one entry per agent",
        )?;
        let field = format!("links.agents[{k}]");
        check_period(
            &format!("{field}.sample_period (agent {})", i + 1),
            entry.sample_period,
            timing,
        )?;
        periods[i] = entry.sample_period;
    }
    Ok(periods)
}

/// A sample period: 0 (continuous) or a finite number at least the smallest usable period.
fn check_period(field: &str, v: f64, timing: &LinkTiming) -> Result<(), ScenarioErrorKind> {
    if !(v.is_finite() && v >= 0.0) {
        return Err(invalid(
            field,
            format!("{v}: a sample period is a finite number of seconds ≥ 0 (0 = continuous)"),
        ));
    }
    let min = timing.min_sample_period();
    if v > 0.0 && v < min {
        return Err(invalid(
            field,
            format!(
                "{v:e} s is below the smallest sample period {min:e} s (4 × the skipped interval \
                 before T, and 1e-12 of the run's time scale: docs/model.md §10.1)"
            ),
        ));
    }
    Ok(())
}

/// A delay (finite, ≥ 0) or a loss probability (in [0, 1)).
fn check_setting(field: &str, v: f64, is_loss: bool) -> Result<(), ScenarioErrorKind> {
    if is_loss {
        if !(0.0..1.0).contains(&v) {
            return Err(invalid(
                field,
                format!("{v}: a loss is a probability in [0, 1)"),
            ));
        }
    } else if !(v.is_finite() && v >= 0.0) {
        return Err(invalid(
            field,
            format!("{v}: a delay is a finite number of seconds ≥ 0"),
        ));
    }
    Ok(())
}

/// Applies `links.edges[k]` to the edge (both directions) or the one direction it names.
fn apply_edge_entry(
    k: usize,
    entry: &LinkEdge,
    net: &NetworkSection,
    index: &HashMap<(usize, usize), usize>,
    timing: &LinkTiming,
    edges: &mut [EdgeSettings],
) -> Result<(), ScenarioErrorKind> {
    let field = format!("links.edges[{k}]");
    let n_agents = net.agents;
    let (ends, directed) = match (entry.between, entry.from, entry.to) {
        (Some(pair), None, None) => (pair, false),
        (None, Some(from), Some(to)) => ([from, to], true),
        (Some(_), _, _) => {
            return Err(invalid(
                field,
                "gives both `between` and `from`/`to`: an entry is one edge (between) or one \
                 direction (from, to)",
            ));
        }
        _ => {
            return Err(invalid(
                field,
                "needs `between = [i, j]` (both directions) or both `from` and `to` (one \
                 direction)",
            ));
        }
    };
    let key_of = if directed {
        ["from", "to"]
    } else {
        ["between"; 2]
    };
    let a = agent_index(&format!("{field}.{}", key_of[0]), ends[0], n_agents)?;
    let b = agent_index(&format!("{field}.{}", key_of[1]), ends[1], n_agents)?;
    let what = if directed {
        format!("link {} → {}", a + 1, b + 1)
    } else {
        format!("edge {}–{}", a + 1, b + 1)
    };
    let Some(&e) = index.get(&(a.min(b), a.max(b))) else {
        return Err(invalid(
            format!("{field}.{}", if directed { "from" } else { "between" }),
            format!("{what}: there is no such edge in network.edges"),
        ));
    };
    let described = format!("{field} ({what})");
    for (name, v) in [("delay", entry.delay), ("loss", entry.loss)] {
        if let Some(v) = v {
            check_setting(&format!("{described}.{name}"), v, name == "loss")?;
        }
    }
    let settings = &mut edges[e];
    let forward = net.edges[e].between[0] - 1 == a;
    let dirs: &[usize] = if !directed {
        &[0, 1]
    } else if forward {
        &[0]
    } else {
        &[1]
    };
    if directed {
        if entry.active.is_some() {
            return Err(invalid(
                format!("{described}.active"),
                "`active` belongs to an edge (both directions): give it in a `between` entry",
            ));
        }
        if let Some(first) = settings.direction_entry[dirs[0]].replace(k) {
            return Err(invalid(
                described,
                format!("the {what} already has links.edges[{first}]: one entry per direction"),
            ));
        }
    } else {
        if let Some(first) = settings.between_entry.replace(k) {
            return Err(invalid(
                described,
                format!("the {what} already has links.edges[{first}]: one entry per edge"),
            ));
        }
        if let Some(active) = &entry.active {
            settings.active = Some(active_intervals(&described, active, timing)?);
        }
    }
    for &d in dirs {
        for (slot, (name, v)) in [("delay", entry.delay), ("loss", entry.loss)]
            .into_iter()
            .enumerate()
        {
            if let Some(value) = v {
                settings.dirs[d][slot] = Setting {
                    value,
                    field: format!("{described}.{name}"),
                };
            }
        }
    }
    Ok(())
}

/// The `active` intervals of an edge: pairs, in order, separated, none of their bounds inside
/// the interval (T⁻, t0 + T) the clock does not integrate.
fn active_intervals(
    described: &str,
    given: &[Vec<f64>],
    timing: &LinkTiming,
) -> Result<ActiveIntervals, ScenarioErrorKind> {
    let field = format!("{described}.active");
    let mut pairs = Vec::with_capacity(given.len());
    for (m, pair) in given.iter().enumerate() {
        let Ok(pair) = <[f64; 2]>::try_from(pair.as_slice()) else {
            return Err(invalid(
                format!("{field}[{m}]"),
                format!("has {} entries: an interval is [start, end]", pair.len()),
            ));
        };
        pairs.push(pair);
    }
    let active = ActiveIntervals::new(pairs).map_err(|e| invalid(&field, e.to_string()))?;
    if let Some(skip) = timing.skipped {
        for (m, bound) in active.intervals().iter().enumerate() {
            if let Some(&t) = bound.iter().find(|&&t| t > skip.t_minus && t < skip.t_star) {
                return Err(invalid(
                    format!("{field}[{m}]"),
                    format!(
                        "{t} lies in (T⁻, t0 + T) = ({}, {}), which the clock does not integrate \
                         (docs/model.md §8); move it to t0 + T or before T⁻",
                        skip.t_minus, skip.t_star
                    ),
                ));
            }
        }
    }
    Ok(active)
}
