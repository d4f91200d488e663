//! The paper's figures, for any scenario, from the result files: ŷ per agent (Fig. 2, or Fig. 3
//! for the asymptotic protocol), observer errors (Fig. 4a), disturbance estimate errors
//! (Fig. 4b), E(t) (Fig. 4c) and control inputs (Fig. 5).

use super::data::{AgentTrack, Metrics, RunInfo, Trajectory};
use super::decimate::{Pts, clip_x, log10_pos, segments};
use super::render::{Axis, Figure, Line, Panel, Row, Scale, human, subscript};
use plotters::prelude::RGBColor;

pub const WIDTH: u32 = 1200;
const ROW: u32 = 290;

pub const BLACK: RGBColor = RGBColor(25, 25, 25);
pub const GREY: RGBColor = RGBColor(110, 110, 110);
pub const E_YHAT: RGBColor = RGBColor(31, 78, 160);
pub const E_Y: RGBColor = RGBColor(200, 60, 40);

/// Agent colours: blues for V1, oranges for V2, darker to lighter by position in the group.
pub fn agent_color(group: u8, rank: usize, count: usize) -> RGBColor {
    let (a, b) = if group == 2 {
        ((166.0, 54.0, 3.0), (253.0, 150.0, 60.0))
    } else {
        ((8.0, 56.0, 130.0), (95.0, 165.0, 215.0))
    };
    let f = if count <= 1 {
        0.5
    } else {
        rank as f64 / (count - 1) as f64
    };
    let mix = |x: f64, y: f64| (x + (y - x) * f).round() as u8;
    RGBColor(mix(a.0, b.0), mix(a.1, b.1), mix(a.2, b.2))
}

/// "1–4, 7" for a list of agent ids.
pub fn id_ranges(ids: &[usize]) -> String {
    let mut parts = Vec::new();
    let mut i = 0;
    while i < ids.len() {
        let mut j = i;
        while j + 1 < ids.len() && ids[j + 1] == ids[j] + 1 {
            j += 1;
        }
        parts.push(if j > i + 1 {
            format!("{}–{}", ids[i], ids[j])
        } else if j == i + 1 {
            format!("{}, {}", ids[i], ids[j])
        } else {
            ids[i].to_string()
        });
        i = j + 1;
    }
    let s = parts.join(", ");
    if s.chars().count() > 40 {
        format!("{} agents", ids.len())
    } else {
        s
    }
}

pub fn group_label(traj: &Trajectory, g: u8) -> String {
    let ids: Vec<usize> = traj
        .agents
        .iter()
        .filter(|a| a.group == g)
        .map(|a| a.id)
        .collect();
    format!("V{}: agents {}", subscript(usize::from(g)), id_ranges(&ids))
}

pub fn protocol_text(info: &RunInfo) -> String {
    if info.prescribed() {
        let repeated = if info.repeats {
            ", repeated at every t0 + kT (after_T = repeat)"
        } else {
            ""
        };
        format!(
            "prescribed-time protocol, T = {} s{repeated}",
            t_text(info.t_prescribed)
        )
    } else {
        "asymptotic protocol (c(t) ≡ 1)".to_string()
    }
}

pub fn t_text(v: f64) -> String {
    let s = human(v, 4);
    if s.contains('.') && !s.contains('×') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s
    }
}

/// Time range of the figures: t0 to the last time any file reached.
pub fn time_range(
    info: &RunInfo,
    metrics: Option<&Metrics>,
    traj: Option<&Trajectory>,
) -> (f64, f64) {
    let mut hi = f64::NEG_INFINITY;
    if let Some(&t) = metrics.and_then(|m| m.t.last()) {
        hi = hi.max(t);
    }
    if let Some(tr) = traj {
        for a in &tr.agents {
            if let Some(&t) = a.t.last() {
                hi = hi.max(t);
            }
        }
    }
    let lo = info.t0;
    if hi.partial_cmp(&lo) != Some(std::cmp::Ordering::Greater) {
        hi = info.t_end.filter(|&e| e > lo).unwrap_or(lo + 1.0);
    }
    (lo, hi)
}

/// Padded linear range of every finite y in `lines`.
pub fn linear_range(lines: &[Line]) -> (f64, f64) {
    let mut lo = f64::INFINITY;
    let mut hi = f64::NEG_INFINITY;
    for l in lines {
        for s in &l.segs {
            for &(_, y) in s {
                lo = lo.min(y);
                hi = hi.max(y);
            }
        }
    }
    if !lo.is_finite() || !hi.is_finite() {
        return (-1.0, 1.0);
    }
    if hi - lo <= f64::EPSILON * hi.abs().max(lo.abs()).max(1e-300) {
        let d = if lo == 0.0 { 1.0 } else { lo.abs() * 0.1 };
        return (lo - d, hi + d);
    }
    let pad = 0.05 * (hi - lo);
    (lo - pad, hi + pad)
}

/// Decade range of every y (already log10) in `lines`.
pub fn log_range(lines: &[Line]) -> (f64, f64) {
    let (lo, hi) = lines
        .iter()
        .flat_map(|l| l.segs.iter().flatten())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| {
            (a.min(p.1), b.max(p.1))
        });
    if !lo.is_finite() || !hi.is_finite() {
        return (-1.0, 1.0);
    }
    let (mut a, mut b) = (lo.floor(), hi.ceil());
    if b - a < 1.0 {
        a -= 0.5;
        b += 0.5;
    }
    if hi >= b - 0.02 {
        b += 0.5;
    }
    (a, b)
}

/// A vertical dashed line at T across `y`; with repeated windows, one at every window end.
pub fn t_marker(info: &RunInfo, y: (f64, f64)) -> Line {
    let ends = info.window_ends();
    let label = if !info.prescribed() {
        format!("T = {} s (not used by this protocol)", t_text(info.t_star))
    } else if let [first, second, .., last] = ends.as_slice() {
        let listed = if ends.len() <= 4 {
            ends.iter()
                .map(|&t| t_text(t))
                .collect::<Vec<_>>()
                .join(", ")
        } else {
            format!(
                "{}, {}, …, {}",
                t_text(*first),
                t_text(*second),
                t_text(*last)
            )
        };
        format!(
            "window ends t0 + kT = {listed} s (T = {} s, repeated)",
            t_text(info.t_prescribed)
        )
    } else {
        format!("prescribed time T = {} s", t_text(info.t_star))
    };
    Line {
        label: Some(label),
        color: GREY,
        width: 1.3,
        dashed: true,
        segs: ends.iter().map(|&t| vec![(t, y.0), (t, y.1)]).collect(),
    }
}

pub const ONSET: RGBColor = RGBColor(150, 60, 170);

/// Vertical dashed lines at the disturbance onsets inside `trange`, across `y`; with
/// `labelled`, the first carries a legend entry naming every onset.
pub fn onset_markers(
    info: &RunInfo,
    y: (f64, f64),
    trange: (f64, f64),
    labelled: bool,
) -> Vec<Line> {
    let inside: Vec<&(f64, Vec<usize>)> = info
        .onsets
        .iter()
        .filter(|(t, _)| *t >= trange.0 && *t <= trange.1)
        .collect();
    let label = {
        let each: Vec<String> = inside
            .iter()
            .map(|(t, ids)| {
                let who = if ids.len() == 1 { "agent" } else { "agents" };
                format!("{who} {} at {} s", id_ranges(ids), t_text(*t))
            })
            .collect();
        let all = each.join("; ");
        let what = if each.len() == 1 { "onset" } else { "onsets" };
        match inside.as_slice() {
            [first, .., last] if all.chars().count() > 60 => format!(
                "disturbance onsets: {} instants, t = {} … {} s",
                inside.len(),
                t_text(first.0),
                t_text(last.0)
            ),
            _ => format!("disturbance {what}: {all}"),
        }
    };
    inside
        .iter()
        .enumerate()
        .map(|(i, (t, _))| Line {
            label: (labelled && i == 0).then(|| label.clone()),
            color: ONSET,
            width: 1.1,
            dashed: true,
            segs: vec![vec![(*t, y.0), (*t, y.1)]],
        })
        .collect()
}

pub const SWITCH: RGBColor = RGBColor(200, 120, 20);

/// Vertical dotted-dashed lines at the topology's switch instants inside `trange`, across `y`;
/// with `labelled`, the first carries a legend entry.
pub fn switch_markers(
    info: &RunInfo,
    y: (f64, f64),
    trange: (f64, f64),
    labelled: bool,
) -> Vec<Line> {
    let inside: Vec<f64> = info
        .switches
        .iter()
        .copied()
        .filter(|t| *t >= trange.0 && *t <= trange.1)
        .collect();
    let label = match inside.as_slice() {
        [t] => format!("topology switch at {} s", t_text(*t)),
        [first, .., last] if inside.len() > 4 => format!(
            "topology switches: {} instants, t = {} … {} s",
            inside.len(),
            t_text(*first),
            t_text(*last)
        ),
        _ => format!(
            "topology switches at {} s",
            inside
                .iter()
                .map(|t| t_text(*t))
                .collect::<Vec<_>>()
                .join(", ")
        ),
    };
    inside
        .iter()
        .enumerate()
        .map(|(i, t)| Line {
            label: (labelled && i == 0).then(|| label.clone()),
            color: SWITCH,
            width: 1.1,
            dashed: true,
            segs: vec![vec![(*t, y.0), (*t, y.1)]],
        })
        .collect()
}

fn lin_segs(t: &[f64], v: &[f64]) -> Vec<Pts> {
    segments(t, v, Some).0
}

/// Zeros cannot go on a log axis: the legend says how many were left out.
fn dropped_note(label: &str, dropped: usize, nonfinite: usize) -> String {
    let mut s = label.to_string();
    let zeros = dropped - nonfinite;
    if zeros > 0 {
        s += &format!(
            " ({zeros} zero value{} not drawn)",
            if zeros == 1 { "" } else { "s" }
        );
    }
    if nonfinite > 0 {
        s += &format!(" ({nonfinite} non-finite not drawn)");
    }
    s
}

/// `v` over `x` on a log y axis (zeros and non-finite values left out, and counted in the label).
pub fn log_line(x: &[f64], v: &[f64], label: &str, color: RGBColor, width: f64) -> Line {
    let (segs, dropped) = segments(x, v, log10_pos);
    let nonfinite = v.iter().filter(|x| !x.is_finite()).count();
    Line {
        label: Some(dropped_note(label, dropped, nonfinite)),
        color,
        width,
        dashed: false,
        segs,
    }
}

/// `v` over `t` on a linear y axis.
fn lin_line(t: &[f64], v: &[f64], label: &str, color: RGBColor, width: f64) -> Line {
    Line {
        label: Some(label.to_string()),
        color,
        width,
        dashed: false,
        segs: lin_segs(t, v),
    }
}

/// The log axis of the consensus error E(t), over `range` (log10 values).
pub fn e_log_axis(range: (f64, f64)) -> Axis {
    Axis {
        labels: Vec::new(),
        scale: Scale::Log,
        range,
        desc: "E(t) [output units], log".into(),
    }
}

pub fn t_axis(range: (f64, f64)) -> Axis {
    Axis {
        labels: Vec::new(),
        scale: Scale::Linear,
        range,
        desc: "t [s]".into(),
    }
}

/// A panel of `lines` over t with its legend: the y range fitted to the lines, T marked.
pub fn time_panel(
    info: &RunInfo,
    trange: (f64, f64),
    (scale, desc): (Scale, &str),
    mut lines: Vec<Line>,
    notes: Vec<String>,
) -> Panel {
    let range = if scale == Scale::Log {
        log_range(&lines)
    } else {
        linear_range(&lines)
    };
    lines.extend(onset_markers(info, range, trange, true));
    lines.extend(switch_markers(info, range, trange, true));
    lines.push(t_marker(info, range));
    Panel {
        caption: None,
        x: t_axis(trange),
        y: Axis {
            labels: Vec::new(),
            scale,
            range,
            desc: desc.into(),
        },
        lines,
        legend: true,
        notes,
    }
}

/// One line per agent with the points `segs(agent)`, coloured by group and by rank in it;
/// with `labelled`, the first line of each group carries the group's legend entry.
pub fn agent_lines(
    traj: &Trajectory,
    width: f64,
    labelled: bool,
    mut segs: impl FnMut(&AgentTrack) -> Vec<Pts>,
) -> Vec<Line> {
    let counts = [1u8, 2].map(|g| traj.agents.iter().filter(|a| a.group == g).count());
    let mut rank = [0usize; 2];
    let mut seen = [false; 2];
    traj.agents
        .iter()
        .map(|a| {
            let g = usize::from(a.group.clamp(1, 2)) - 1;
            let label = (labelled && !seen[g]).then(|| group_label(traj, a.group));
            seen[g] = true;
            let color = agent_color(a.group, rank[g], counts[g]);
            rank[g] += 1;
            Line {
                label,
                color,
                width,
                dashed: false,
                segs: segs(a),
            }
        })
        .collect()
}

/// Component k of ŷᵢ of every agent, unclipped (the panels of `ptbc compare`).
pub fn yhat_lines(traj: &Trajectory, k: usize, width: f64) -> Vec<Line> {
    agent_lines(traj, width, k == 0, |a| lin_segs(&a.t, &a.yhat[k]))
}

/// The figures of per-agent panels: one panel per component of a quantity of trajectory.csv,
/// then, when metrics.csv was read, one panel of its max-norm column over the whole run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PerAgent {
    /// Fig. 2 / Fig. 3: ŷ_i per component.
    Yhat,
    /// Fig. 4a: y_i − ŷ_i per component, and max_i ‖y_i − ŷ_i‖ on a log axis.
    ObserverError,
    /// Fig. 4b: ω_i − ω̂_i per component, and max_i ‖ω_i − ω̂_i‖ on a log axis.
    DisturbanceError,
    /// Fig. 5: u_i per component, and max_i ‖u_i‖ at every grid point.
    Control,
}

impl PerAgent {
    fn what(self) -> &'static str {
        match self {
            Self::Yhat => "observer outputs ŷᵢ(t) = C x̂ᵢ(t)",
            Self::ObserverError => "observer output errors yᵢ − ŷᵢ",
            Self::DisturbanceError => "disturbance estimate errors ωᵢ − ω̂ᵢ",
            Self::Control => "control inputs uᵢ(t)",
        }
    }

    fn paper(self, prescribed: bool) -> &'static str {
        match self {
            Self::Yhat if prescribed => "Fig. 2",
            Self::Yhat => "Fig. 3",
            Self::ObserverError => "Fig. 4a",
            Self::DisturbanceError => "Fig. 4b",
            Self::Control => "Fig. 5",
        }
    }

    /// Components of the outputs (m) rather than of the state (n).
    fn of_outputs(self) -> bool {
        matches!(self, Self::Yhat | Self::ObserverError)
    }

    fn unit(self) -> &'static str {
        if self.of_outputs() {
            "[output units]"
        } else {
            "[x units/s]"
        }
    }

    fn value(self, a: &AgentTrack, k: usize) -> Vec<f64> {
        match self {
            Self::Yhat => a.yhat[k].clone(),
            Self::ObserverError => minus(&a.y[k], &a.yhat[k]),
            Self::DisturbanceError => minus(&a.w[k], &a.what[k]),
            Self::Control => a.u[k].clone(),
        }
    }

    /// The y axis of component k.
    fn desc(self, k: usize) -> String {
        let c = comp(k);
        let what = match self {
            Self::Yhat => format!("ŷ{c}(t)"),
            Self::ObserverError => format!("y{c} − ŷ{c}"),
            Self::DisturbanceError => format!("ω{c} − ω̂{c}"),
            Self::Control => format!("u{c}(t)"),
        };
        format!("{what} {}", self.unit())
    }

    /// The metrics.csv column under the per-agent panels, its axis and its name.
    fn metric(self, m: &Metrics) -> Option<(&[f64], Scale, &'static str)> {
        match self {
            Self::Yhat => None,
            Self::ObserverError => Some((&m.observer_error, Scale::Log, "maxᵢ ‖yᵢ − ŷᵢ‖")),
            Self::DisturbanceError => Some((&m.disturbance_error, Scale::Log, "maxᵢ ‖ωᵢ − ω̂ᵢ‖")),
            Self::Control => Some((&m.control_max, Scale::Linear, "maxᵢ ‖uᵢ‖")),
        }
    }
}

/// The figure `fig` of the run `info`.
pub fn per_agent(
    fig: PerAgent,
    info: &RunInfo,
    traj: &Trajectory,
    m: Option<&Metrics>,
    trange: (f64, f64),
) -> Figure {
    let (title, subtitle) = header(info, fig.what(), fig.paper(info.prescribed()), Some(traj));
    let count = if fig.of_outputs() { traj.m } else { traj.n };
    // The observer error typically dies out in a fraction of a second: zoom the per-agent
    // panels onto it when it does (the log panel keeps the whole run).
    let (window, note) = match fig {
        PerAgent::DisturbanceError => zoom(traj, fig, count, trange, "|ωᵢ − ω̂ᵢ|"),
        _ => (trange, None),
    };
    let mut panels = agent_panels(info, traj, window, fig, count, note.as_deref());
    if let Some(m) = m
        && let Some((column, scale, name)) = fig.metric(m)
    {
        let desc = format!("{name} {}", fig.unit());
        let (line, axis) = if scale == Scale::Log {
            (log_line(&m.t, column, name, BLACK, 1.4), ", log axis")
        } else {
            let label = format!("{name} at every grid point");
            (lin_line(&m.t, column, &label, BLACK, 1.4), "")
        };
        panels.push(time_panel(
            info,
            trange,
            (scale, &desc),
            vec![line],
            vec![format!("metrics.csv: all {} grid points{axis}", m.len())],
        ));
    }
    Figure {
        title,
        subtitle,
        width: WIDTH,
        rows: panels
            .into_iter()
            .map(|p| Row {
                height: ROW,
                panels: vec![p],
            })
            .collect(),
    }
}

/// One panel per component k < `count` of `fig` over `trange`; `zoom_note` under the first.
fn agent_panels(
    info: &RunInfo,
    traj: &Trajectory,
    trange: (f64, f64),
    fig: PerAgent,
    count: usize,
    zoom_note: Option<&str>,
) -> Vec<Panel> {
    (0..count)
        .map(|k| {
            let mut nonfinite = 0;
            let mut lines = agent_lines(traj, 1.25, k == 0, |a| {
                let v = fig.value(a, k);
                nonfinite += v.iter().filter(|x| !x.is_finite()).count();
                clip_x(lin_segs(&a.t, &v), trange.0, trange.1)
            });
            // Draw V1 over V2 in the order of the legend.
            let y = linear_range(&lines);
            lines.extend(onset_markers(info, y, trange, k == 0));
            lines.extend(switch_markers(info, y, trange, k == 0));
            if info
                .window_ends()
                .iter()
                .any(|&t| t >= trange.0 && t <= trange.1)
            {
                let mut marker = t_marker(info, y);
                if k != 0 {
                    marker.label = None;
                }
                lines.push(marker);
            }
            let mut notes = Vec::new();
            if k == 0
                && let Some(n) = zoom_note
            {
                notes.push(n.to_string());
            }
            if nonfinite > 0 {
                notes.push(format!("{nonfinite} non-finite values not drawn"));
            }
            Panel {
                caption: None,
                x: t_axis(trange),
                y: Axis {
                    labels: Vec::new(),
                    scale: Scale::Linear,
                    range: y,
                    desc: fig.desc(k),
                },
                lines,
                legend: k == 0,
                notes,
            }
        })
        .collect()
}

/// The window of the per-agent panels when `fig`'s quantity (named `what`) dies out early in
/// the run, with the note that says so; the whole run otherwise.
fn zoom(
    traj: &Trajectory,
    fig: PerAgent,
    count: usize,
    trange: (f64, f64),
    what: &str,
) -> ((f64, f64), Option<String>) {
    match active_until(traj, &|a, k| fig.value(a, k), count) {
        Some(ta) if ta < trange.0 + 0.2 * (trange.1 - trange.0) => {
            // At least 30 recording intervals, so the window is not two or three samples wide.
            let rec = recording_interval(traj).unwrap_or(0.0);
            let span = (1.5 * (ta - trange.0)).max(30.0 * rec).max(1e-9);
            let hi = (trange.0 + super::render::nice_ceil(span)).min(trange.1);
            (
                (trange.0, hi),
                Some(format!(
                    "zoomed to t ≤ {} s: afterwards {what} < 10⁻³ of its peak (whole run: log panel, every grid point)",
                    t_text(hi)
                )),
            )
        }
        _ => (trange, None),
    }
}

fn comp(k: usize) -> String {
    format!("ᵢ{}", subscript(k + 1))
}

fn minus(a: &[f64], b: &[f64]) -> Vec<f64> {
    a.iter().zip(b).map(|(x, y)| x - y).collect()
}

fn header(
    info: &RunInfo,
    what: &str,
    paper: &str,
    traj: Option<&Trajectory>,
) -> (String, Vec<String>) {
    let title = format!("{} — {what}", info.name);
    let mut sub = vec![match traj {
        Some(tr) => format!(
            "{}; N = {} agents, {} (blue), {} (orange); cf. Wang & Guo 2025, {paper}",
            protocol_text(info),
            tr.agents.len(),
            group_label(tr, 1),
            group_label(tr, 2)
        ),
        None => format!("{}; cf. Wang & Guo 2025, {paper}", protocol_text(info)),
    }];
    match info.status.as_deref() {
        Some("completed") => {}
        Some(st) => sub.push(format!(
            "run {st}{}: the figure shows what was written",
            info.reason
                .as_ref()
                .map(|r| format!(" ({r})"))
                .unwrap_or_default()
        )),
        None => sub.push(
            "no summary.json: the run did not finish; the figure shows what was written".into(),
        ),
    }
    (title, sub)
}

/// Median spacing of the recording points.
fn recording_interval(traj: &Trajectory) -> Option<f64> {
    let t = &traj.agents.first()?.t;
    let mut d: Vec<f64> = t
        .windows(2)
        .map(|w| w[1] - w[0])
        .filter(|d| *d > 0.0)
        .collect();
    if d.is_empty() {
        return None;
    }
    d.sort_by(f64::total_cmp);
    Some(d[d.len() / 2])
}

/// Last recording time at which any |series| exceeds 10⁻³ of its peak over all agents.
fn active_until(
    traj: &Trajectory,
    series: &dyn Fn(&AgentTrack, usize) -> Vec<f64>,
    count: usize,
) -> Option<f64> {
    let all: Vec<(&AgentTrack, Vec<Vec<f64>>)> = traj
        .agents
        .iter()
        .map(|a| (a, (0..count).map(|k| series(a, k)).collect()))
        .collect();
    let peak = all
        .iter()
        .flat_map(|(_, v)| v.iter().flatten())
        .filter(|x| x.is_finite())
        .fold(0.0f64, |m, x| m.max(x.abs()));
    if peak == 0.0 {
        return None;
    }
    let mut last: Option<f64> = None;
    for (a, v) in &all {
        for comp in v {
            for (j, x) in comp.iter().enumerate() {
                // NaN counts as active.
                if x.abs() >= 1e-3 * peak || x.is_nan() {
                    last = Some(last.map_or(a.t[j], |l: f64| l.max(a.t[j])));
                }
            }
        }
    }
    last
}

/// Value of `v` at the grid point t == `at` exactly.
pub fn at_time(m: &Metrics, v: &[f64], at: f64) -> Option<f64> {
    m.t.iter().position(|&t| t == at).map(|i| v[i])
}

/// Fig. 4c: E(t) on a linear axis, on a log axis, and before T against T − t (log–log).
pub fn consensus_error(
    info: &RunInfo,
    m: &Metrics,
    traj: Option<&Trajectory>,
    trange: (f64, f64),
) -> Figure {
    let (title, mut subtitle) = header(
        info,
        "consensus error E(t) = Σⱼ≠₁ ‖ŷ₁ − s₁ⱼ ŷⱼ‖ (and E_y on y)",
        "Fig. 4c",
        traj,
    );
    // One line per failing condition, what that means once.
    let failing = &info.failing_conditions;
    subtitle.extend(failing.iter().enumerate().map(|(i, f)| {
        let f = super::text::drawable(f);
        if i + 1 == failing.len() {
            format!("{f}: convergence is not guaranteed by Theorem 1, the figure shows what the run gives")
        } else {
            f
        }
    }));
    let name_yhat = "E(t) on ŷ (the paper's E)";
    let name_y = "E_y(t) on the true outputs y";
    let lin = vec![
        lin_line(&m.t, &m.e_y, name_y, E_Y, 1.5),
        lin_line(&m.t, &m.e_yhat, name_yhat, E_YHAT, 1.5),
    ];
    let log = vec![
        log_line(&m.t, &m.e_y, name_y, E_Y, 1.5),
        log_line(&m.t, &m.e_yhat, name_yhat, E_YHAT, 1.5),
    ];
    let mut rows = vec![
        Row {
            height: ROW,
            panels: vec![time_panel(
                info,
                trange,
                (Scale::Linear, "E(t) [output units]"),
                lin,
                vec![],
            )],
        },
        Row {
            height: ROW + 30,
            panels: vec![time_panel(
                info,
                trange,
                (Scale::Log, "E(t) [output units], log"),
                log,
                consensus_notes(info, m),
            )],
        },
    ];
    if info.prescribed()
        && let Some(panel) = time_to_go_panel(info, m)
    {
        rows.push(Row {
            height: ROW + 20,
            panels: vec![panel],
        });
    }
    Figure {
        title,
        subtitle,
        width: WIDTH,
        rows,
    }
}

/// E and E_y at T− and their maxima after T, under the log panel of Fig. 4c.
fn consensus_notes(info: &RunInfo, m: &Metrics) -> Vec<String> {
    let mut notes = vec![format!(
        "metrics.csv: all {} grid points; each pixel column draws its min and max",
        m.len()
    )];
    if let Some(tm) = info.t_minus
        && let (Some(a), Some(b)) = (at_time(m, &m.e_yhat, tm), at_time(m, &m.e_y, tm))
    {
        let at = if tm < info.t_star {
            format!(
                "at T− (the last grid point before T, t = T − {} s)",
                human(info.t_star - tm, 2)
            )
        } else {
            format!("at T (t = {} s)", t_text(tm))
        };
        notes.push(format!("{at}: E = {}, E_y = {}", human(a, 2), human(b, 2)));
    }
    if let [_, _, ..] = info.window_e_yhat.as_slice() {
        let each: Vec<String> = info.window_e_yhat.iter().map(|&e| human(e, 2)).collect();
        notes.push(format!(
            "E at every window's end t_k− (summary.json windows): {}",
            each.join(", ")
        ));
    }
    let after: Vec<usize> = (0..m.len()).filter(|&i| m.t[i] >= info.t_star).collect();
    if !after.is_empty() {
        let mx = |v: &[f64]| {
            after
                .iter()
                .map(|&i| v[i])
                .fold(f64::NEG_INFINITY, f64::max)
        };
        notes.push(format!(
            "max after T: E = {}, E_y = {}",
            human(mx(&m.e_yhat), 2),
            human(mx(&m.e_y), 2)
        ));
    }
    notes
}

/// Decades of T − t, counted back from the last grid point before T, over which the slope of
/// E is fitted.
const FIT_DECADES: f64 = 3.0;

/// The least-squares slope of log E against log(T − t) over the last [`FIT_DECADES`] decades
/// before T: (slope, intercept, smallest and largest T − t used, points used), from (T − t, E)
/// pairs with E > 0; `None` with fewer than three points or less than one decade.
fn fit_slope(pts: &[(f64, f64)]) -> Option<(f64, f64, f64, f64, usize)> {
    let d_min = pts
        .iter()
        .map(|p| p.0)
        .filter(|d| *d > 0.0)
        .fold(f64::INFINITY, f64::min);
    let d_max = d_min * 10f64.powf(FIT_DECADES);
    let used: Vec<(f64, f64)> = pts
        .iter()
        .filter(|(d, e)| *d > 0.0 && *d <= d_max && *e > 0.0 && e.is_finite())
        .map(|(d, e)| (d.log10(), e.log10()))
        .collect();
    let n = used.len() as f64;
    let (lo, hi) = used
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| {
            (a.min(p.0), b.max(p.0))
        });
    if used.len() < 3 || hi - lo < 1.0 {
        return None;
    }
    let (mx, my) = (
        used.iter().map(|p| p.0).sum::<f64>() / n,
        used.iter().map(|p| p.1).sum::<f64>() / n,
    );
    let sxy: f64 = used.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    let sxx: f64 = used.iter().map(|p| (p.0 - mx) * (p.0 - mx)).sum();
    let slope = sxy / sxx;
    Some((
        slope,
        my - slope * mx,
        10f64.powf(lo),
        10f64.powf(hi),
        used.len(),
    ))
}

/// The straight line `y(x)` for x in `xs`, cut to the part inside `ys` (empty when none is).
fn clip_line(y: impl Fn(f64) -> f64, xs: (f64, f64), ys: (f64, f64)) -> Pts {
    let (mut a, mut b) = xs;
    let slope = (y(b) - y(a)) / (b - a);
    if slope != 0.0 && slope.is_finite() {
        // x where the line crosses each y bound, ordered along x.
        let cross = |bound: f64| a + (bound - y(a)) / slope;
        let (lo, hi) = (cross(ys.0), cross(ys.1));
        let (lo, hi) = if lo <= hi { (lo, hi) } else { (hi, lo) };
        a = a.max(lo);
        b = b.min(hi);
    } else if !(ys.0..=ys.1).contains(&y(a)) {
        return Vec::new();
    }
    if a >= b {
        return Vec::new();
    }
    vec![(a, y(a)), (b, y(b))]
}

/// E and E_y before T against the time to go T − t, log–log, with the least-squares slope of E
/// over the last decades before T drawn over the range it was fitted on; `None` with fewer
/// than two grid points before T.
fn time_to_go_panel(info: &RunInfo, m: &Metrics) -> Option<Panel> {
    let pre: Vec<usize> = (0..m.len())
        .filter(|&i| m.t[i] < info.t_star && m.t[i] >= info.t0)
        .collect();
    if pre.len() < 2 {
        return None;
    }
    let x: Vec<f64> = pre
        .iter()
        .map(|&i| -(info.t_star - m.t[i]).log10())
        .collect();
    let pick = |v: &[f64]| pre.iter().map(|&i| v[i]).collect::<Vec<f64>>();
    let (ey, eyh) = (pick(&m.e_y), pick(&m.e_yhat));
    let mut lines = vec![
        log_line(&x, &ey, "E_y", E_Y, 1.5),
        log_line(&x, &eyh, "E (on ŷ)", E_YHAT, 1.5),
    ];
    let yr = log_range(&lines);
    let xr = {
        let lo = x.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = x.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        (lo - 0.1, hi.ceil().max(hi + 0.1))
    };
    let to_go: Vec<(f64, f64)> = pre
        .iter()
        .map(|&i| (info.t_star - m.t[i], m.e_yhat[i]))
        .collect();
    let note = match fit_slope(&to_go) {
        Some((slope, intercept, d_lo, d_hi, used)) => {
            // In panel coordinates (x = −log₁₀(T − t), y = log₁₀ E) the fit is
            // y = intercept − slope·x; drawn from the left edge to the last point, so that
            // where E leaves the power law shows (under the data, over the fitted range).
            let y_at = |x: f64| intercept - slope * x;
            let x_end = -d_lo.log10();
            lines.push(Line {
                label: Some(format!(
                    "least-squares fit over T − t ≤ {} s: E ∝ (T − t)^{slope:.2}",
                    human(d_hi, 2)
                )),
                color: GREY,
                width: 1.2,
                dashed: true,
                segs: vec![clip_line(y_at, (xr.0, x_end), yr)],
            });
            format!(
                "before T only ({} grid points); slope of log E against log(T − t), least squares over the last {FIT_DECADES} decades before T (T − t from {} to {} s, {used} points): {slope:.2}",
                pre.len(),
                human(d_lo, 2),
                human(d_hi, 2)
            )
        }
        None => format!(
            "before T only ({} grid points); fewer than 3 of them with E > 0 within {FIT_DECADES} decades of T − t before T, spanning at least one: no slope fitted",
            pre.len()
        ),
    };
    Some(Panel {
        caption: None,
        x: Axis {
            labels: Vec::new(),
            scale: Scale::NegLog,
            range: xr,
            desc: format!(
                "time to go T − t [s] (log, t → T⁻ to the right; last point T − t = {})",
                human(info.t_star - m.t[*pre.last().unwrap_or(&0)], 2)
            ),
        },
        y: e_log_axis(yr),
        lines,
        legend: true,
        notes: vec![note],
    })
}
