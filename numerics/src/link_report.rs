//! What a run reports about its links (docs/model.md §10.6, §11.1): `links.csv` (one row per
//! directed link with its sample counts), the `links` record of summary.json (settings, totals,
//! the worst link, the topology epochs with their spans and λ2). Everything is computed from the scenario's [`LinkModel`] and the time the
//! run reached, so `ptbc simulate` and the coordinator of `ptbc run` write the same bytes.

use crate::links::{LinkCounts, LinkModel};
use crate::scenario::Scenario;
use serde::{Deserialize, Serialize};
use std::fmt::Write as _;

/// The header of links.csv.
pub const LINKS_HEADER: &str =
    "sender,receiver,sample_period,delay,loss,sent,delivered,dropped,in_flight";

/// The four counts summed over all links.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct LinkTotals {
    /// Samples taken, over all links.
    pub sent: u64,
    /// Samples arrived and not dropped.
    pub delivered: u64,
    /// Samples dropped.
    pub dropped: u64,
    /// Samples neither yet.
    pub in_flight: u64,
}

/// One directed link and its counts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LinkRow {
    /// Sender j, 1-based.
    pub sender: usize,
    /// Receiver i, 1-based.
    pub receiver: usize,
    /// Ts of the sender.
    pub sample_period: f64,
    /// Seconds.
    pub delay: f64,
    /// Probability.
    pub loss: f64,
    /// Its counts up to the last grid point reached.
    #[serde(flatten)]
    pub counts: LinkCounts,
}

/// One topology epoch with its graph's λ2.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochRecord {
    /// Start.
    pub start: f64,
    /// The next epoch's start, or t_end.
    pub end: f64,
    /// Number of edges active in it.
    pub active_edges: usize,
    /// λ2 of its Laplacian (0 when disconnected).
    pub lambda2: f64,
    /// Whether its graph is connected.
    pub connected: bool,
}

/// summary.json's `links`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LinkReport {
    /// The seed of the loss decisions.
    pub seed: u64,
    /// Ts of every agent as a sender, 0 = continuous.
    pub sample_periods: Vec<f64>,
    /// Agents (1-based) with their own f.
    pub heterogeneous_agents: Vec<usize>,
    /// Every directed link with its settings and counts (the rows of links.csv).
    pub links: Vec<LinkRow>,
    /// The counts summed over all links.
    pub totals: LinkTotals,
    /// The link with the largest dropped/sent (the first in links.csv order on ties), if any
    /// link sent a sample.
    pub worst_link: Option<LinkRow>,
    /// The topology epochs.
    pub epochs: Vec<EpochRecord>,
}

impl LinkReport {
    /// The report of the scenario's links up to `t_last`, the last grid point reached.
    pub fn new(s: &Scenario, t_last: f64) -> Self {
        let model = &s.links;
        let rows: Vec<LinkRow> = model
            .links()
            .iter()
            .zip(model.counts(t_last))
            .map(|(l, counts)| LinkRow {
                sender: l.sender + 1,
                receiver: l.receiver + 1,
                sample_period: l.sample_period,
                delay: l.delay,
                loss: l.loss,
                counts,
            })
            .collect();
        let mut totals = LinkTotals::default();
        let mut worst: Option<(f64, &LinkRow)> = None;
        for r in &rows {
            let c = &r.counts;
            totals.sent += c.sent;
            totals.delivered += c.delivered;
            totals.dropped += c.dropped;
            totals.in_flight += c.in_flight;
            if c.sent > 0 {
                let rate = c.dropped as f64 / c.sent as f64;
                if worst.is_none_or(|(w, _)| rate > w) {
                    worst = Some((rate, r));
                }
            }
        }
        Self {
            seed: model.seed(),
            sample_periods: model.sample_periods().to_vec(),
            heterogeneous_agents: (0..s.n_agents())
                .filter(|&i| s.agent_dynamics.get(i).is_some_and(Option::is_some))
                .map(|i| i + 1)
                .collect(),
            worst_link: worst.map(|(_, r)| r.clone()),
            links: rows,
            totals,
            epochs: epochs(s, model),
        }
    }

    /// links.csv: the header and one row per directed link.
    pub fn csv(&self) -> String {
        let mut out = format!("{LINKS_HEADER}\n");
        for r in &self.links {
            let c = &r.counts;
            // `{}` of f64 is the shortest text that reads back as the same number.
            let _ = writeln!(
                out,
                "{},{},{},{},{},{},{},{},{}",
                r.sender,
                r.receiver,
                r.sample_period,
                r.delay,
                r.loss,
                c.sent,
                c.delivered,
                c.dropped,
                c.in_flight
            );
        }
        out
    }
}

/// The epochs of the model with the λ2 of each one's graph.
fn epochs(s: &Scenario, model: &LinkModel) -> Vec<EpochRecord> {
    model
        .epochs()
        .into_iter()
        .map(|e| {
            let lambda2 = s.graph.lambda2_of(&e.active);
            EpochRecord {
                start: e.start,
                end: e.end,
                active_edges: e.active.iter().filter(|&&a| a).count(),
                connected: lambda2 > 1e-12,
                lambda2,
            }
        })
        .collect()
}
