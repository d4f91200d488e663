//! The events of the link model (docs/model.md §10–§11) as a run passes its grid points: every
//! sample a sender takes, its loss or its arrival at the receiver, and every switch of an edge on
//! or off. Recordings and live views (the MCAP `/links` channel) show them beside the states.
//!
//! The events are a pure function of the [`LinkModel`], like everything the link model decides:
//! they are derived here from the sample indices and instants, not observed in a process, so a
//! recording of `ptbc run` and one of `ptbc simulate` hold the same events.

use crate::links::LinkModel;

/// What happened on a directed link.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LinkEventKind {
    /// The sender took sample k (it goes on the link).
    Sent,
    /// Sample k is dropped by the loss decision (at its sampling instant).
    Lost,
    /// Sample k reached the receiver, which holds it from now on.
    Delivered,
    /// The edge became active (a_ij ≠ 0).
    On,
    /// The edge became inactive (a_ij = 0).
    Off,
}

impl LinkEventKind {
    /// The word used in files: `sent`, `lost`, `delivered`, `on`, `off`.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Sent => "sent",
            Self::Lost => "lost",
            Self::Delivered => "delivered",
            Self::On => "on",
            Self::Off => "off",
        }
    }
}

/// One event on the directed link `sender` → `receiver` (0-based agents).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinkEvent {
    /// The grid instant it takes effect.
    pub t: f64,
    /// j, 0-based.
    pub sender: usize,
    /// i, 0-based.
    pub receiver: usize,
    /// What happened.
    pub kind: LinkEventKind,
    /// The sample's index (sample events only).
    pub sample: Option<u64>,
    /// For `Delivered`: the sample's age on arrival, t − its nominal sampling time.
    pub age: Option<f64>,
}

/// Walks the grid and yields the events since the previous point.
#[derive(Debug, Clone)]
pub struct LinkEventCursor {
    model: LinkModel,
    /// Per directed link: the next sample to report as sent, and as arrived.
    next_sent: Vec<u64>,
    next_arrival: Vec<u64>,
    /// Per directed link: a_ij at the previous point (`None` before the first).
    active: Vec<Option<bool>>,
}

impl LinkEventCursor {
    /// Before the first grid point of a run with these links.
    pub fn new(model: LinkModel) -> Self {
        let n = model.links().len();
        Self {
            model,
            next_sent: vec![0; n],
            next_arrival: vec![0; n],
            active: vec![None; n],
        }
    }

    /// Appends to `out` every event with instant ≤ `t` not reported yet (grid points in
    /// increasing order; the clock lands on every instant, so these are the events at `t` unless
    /// points were left out), in time order, then link order.
    pub fn advance_to(&mut self, t: f64, out: &mut Vec<LinkEvent>) {
        let start = out.len();
        let timing = *self.model.timing();
        let seed = self.model.seed();
        for (l, link) in self.model.links().iter().enumerate() {
            let (sender, receiver) = (link.sender, link.receiver);
            let event = |t, kind, sample, age| LinkEvent {
                t,
                sender,
                receiver,
                kind,
                sample,
                age,
            };
            let active = link.is_active(&timing, t);
            match self.active[l] {
                Some(was) if was != active => {
                    let kind = if active {
                        LinkEventKind::On
                    } else {
                        LinkEventKind::Off
                    };
                    out.push(event(t, kind, None, None));
                }
                _ => {}
            }
            self.active[l] = Some(active);
            if !link.is_sampled() {
                continue;
            }
            let sent_by = timing.samples_by(link.sample_period, t);
            for k in self.next_sent[l]..sent_by {
                let at = timing.sample_instant(link.sample_period, k);
                out.push(event(at, LinkEventKind::Sent, Some(k), None));
                if link.dropped(seed, k) {
                    out.push(event(at, LinkEventKind::Lost, Some(k), None));
                }
            }
            self.next_sent[l] = self.next_sent[l].max(sent_by);
            let arrived_by = link.latest_arrival(&timing, t).map_or(0, |k| k + 1);
            for k in self.next_arrival[l]..arrived_by {
                if !link.dropped(seed, k) {
                    let at = link.arrival_instant(&timing, k);
                    let age = at - timing.nominal_sample_time(link.sample_period, k);
                    out.push(event(at, LinkEventKind::Delivered, Some(k), Some(age)));
                }
            }
            self.next_arrival[l] = self.next_arrival[l].max(arrived_by);
        }
        // Stable: equal instants keep link order, and a sample's events keep theirs.
        out[start..].sort_by(|a, b| a.t.total_cmp(&b.t));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::links::{ActiveIntervals, Direction, EdgeLinks, LinkTiming};

    fn switching(period: f64, delay: f64, loss: f64, active: Option<ActiveIntervals>) -> LinkModel {
        let timing = LinkTiming {
            t0: 0.0,
            t_end: 1.0,
            skipped: None,
        };
        let d = Direction { delay, loss };
        let edge = EdgeLinks {
            between: [0, 1],
            forward: d,
            backward: d,
            active,
        };
        LinkModel::new(timing, 7, vec![period, period], vec![edge]).unwrap()
    }

    fn model(period: f64, delay: f64, loss: f64) -> LinkModel {
        switching(period, delay, loss, None)
    }

    fn walk(m: &LinkModel, grid: &[f64]) -> Vec<LinkEvent> {
        let mut c = LinkEventCursor::new(m.clone());
        let mut out = Vec::new();
        for &t in grid {
            c.advance_to(t, &mut out);
        }
        out
    }

    #[test]
    fn the_counts_of_the_events_are_the_link_counts() {
        let m = model(0.1, 0.25, 0.3);
        let mut grid: Vec<f64> = m.instants();
        grid.insert(0, 0.0);
        grid.push(1.0);
        grid.dedup();
        let events = walk(&m, &grid);
        for (l, counts) in m.links().iter().zip(m.counts(1.0)) {
            let n = |kind| {
                events
                    .iter()
                    .filter(|e| e.sender == l.sender && e.receiver == l.receiver && e.kind == kind)
                    .count() as u64
            };
            assert_eq!(n(LinkEventKind::Sent), counts.sent);
            assert_eq!(n(LinkEventKind::Lost), counts.dropped);
            assert_eq!(n(LinkEventKind::Delivered), counts.delivered);
        }
        assert!(events.windows(2).all(|w| w[0].t <= w[1].t));
        for e in events.iter().filter(|e| e.kind == LinkEventKind::Delivered) {
            assert!((e.age.unwrap() - 0.25).abs() < 1e-12, "{e:?}");
        }
    }

    #[test]
    fn events_on_a_grid_that_lands_on_every_instant_are_at_that_point() {
        let m = model(0.1, 0.0, 0.5);
        let mut grid: Vec<f64> = m.instants();
        grid.push(1.0);
        let mut c = LinkEventCursor::new(m);
        let mut out = Vec::new();
        for &t in &grid {
            out.clear();
            c.advance_to(t, &mut out);
            assert!(out.iter().all(|e| e.t == t), "{t}: {out:?}");
        }
    }

    #[test]
    fn a_switching_edge_turns_off_and_on_at_its_instants() {
        let on = ActiveIntervals::new(vec![[0.0, 0.25], [0.5, 1.0]]).unwrap();
        let m = switching(0.0, 0.0, 0.0, Some(on));
        let events = walk(&m, &[0.0, 0.1, 0.25, 0.3, 0.5, 0.75, 1.0]);
        let got: Vec<_> = events.iter().map(|e| (e.t, e.kind, e.sender)).collect();
        use LinkEventKind::{Off, On};
        // [a, b) is right-open: the edge is off again at b = t_end.
        let want = [0.25, 0.5, 1.0]
            .into_iter()
            .zip([Off, On, Off])
            .flat_map(|(t, k)| [(t, k, 0), (t, k, 1)])
            .collect::<Vec<_>>();
        assert_eq!(got, want);
    }

    #[test]
    fn a_continuous_link_has_no_sample_events() {
        let m = model(0.0, 0.0, 0.0);
        assert!(walk(&m, &[0.0, 0.5, 1.0]).is_empty());
    }
}
