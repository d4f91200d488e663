//! `ptbc compare`: the paper's central claim in one picture. Runs the prescribed-time and the
//! asymptotic protocol (c(t) ≡ 1, the paper's Fig. 3) in process on the same scenario with the
//! same initial values, into DIR/prescribed and DIR/asymptotic, then overlays E(t) on a log
//! axis and ŷ side by side (DIR/compare.png, .svg) and tabulates E at t = 1, 2, T−, t_end, the
//! first times E_y falls below 1e-2 and 1e-3 of E_y(0), and the maxima after T
//! (DIR/compare.json). Every number is a value of a metrics.csv row, read back exactly: the
//! checkpoints t = 1 and t = 2 are added to the scenario's grid when it lacks them.

use crate::args::{Results, RunArgs, prepare_out_dir};
use crate::error::{BadInput, CliResult, EXIT_FAILED};
use crate::plot::data::{self, Metrics, RunInfo, Trajectory};
use crate::plot::figures;
use crate::plot::render::{Axis, Figure, Panel, Row, Scale, human, subscript};
use crate::stdout::out;
use anyhow::{Context, Result, anyhow};
use plotters::prelude::RGBColor;
use ptbc_numerics::scenario::{
    ProtocolKind, Scenario, ScenarioError, apply_disturbance_overrides, read_file,
};
use ptbc_numerics::{Clock, Status};
use ptbc_runtime::signals;
use serde_json::{Value, json};
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

/// Times at which the table reads E_yhat (added to the grid when missing).
const CHECKPOINTS: [f64; 2] = [1.0, 2.0];
/// Thresholds relative to E_y(0) for the first-below times.
const REL: [(f64, &str); 2] = [(1e-2, "first_below_1e2"), (1e-3, "first_below_1e3")];

/// The table's numbers of one protocol, all read from its metrics.csv.
#[derive(Debug, Clone, Default)]
struct Row1 {
    status: String,
    e_y0: Option<f64>,
    at: Vec<(f64, Option<f64>)>,
    t_minus: Option<f64>,
    e_yhat_t_minus: Option<f64>,
    t_last: Option<f64>,
    e_yhat_t_end: Option<f64>,
    first_below: [Option<f64>; 2],
    e_yhat_max_after: Option<f64>,
    e_y_max_after: Option<f64>,
}

fn row_of(m: &Metrics, t_minus: Option<f64>, t_star: f64, status: &str) -> Row1 {
    let at = |t: f64| m.t.iter().position(|&x| x == t).map(|i| m.e_yhat[i]);
    let e_y0 = m.e_y.first().copied();
    let mut first_below = [None; 2];
    if let Some(e0) = e_y0 {
        for (k, (rel, _)) in REL.iter().enumerate() {
            first_below[k] = m.e_y.iter().position(|&v| v < rel * e0).map(|i| m.t[i]);
        }
    }
    let after = |v: &[f64]| {
        m.t.iter()
            .zip(v)
            .filter(|(t, _)| **t >= t_star)
            .map(|(_, v)| *v)
            .fold(None, |a: Option<f64>, v| Some(a.map_or(v, |a| a.max(v))))
    };
    Row1 {
        status: status.to_string(),
        e_y0,
        at: CHECKPOINTS.iter().map(|&t| (t, at(t))).collect(),
        t_minus,
        e_yhat_t_minus: t_minus.and_then(at),
        t_last: m.t.last().copied(),
        e_yhat_t_end: m.e_yhat.last().copied(),
        first_below,
        e_yhat_max_after: after(&m.e_yhat),
        e_y_max_after: after(&m.e_y),
    }
}

fn row_json(r: &Row1, dir: &str) -> Value {
    let mut v = json!({
        "dir": dir,
        "status": r.status,
        "e_y0": r.e_y0,
        "t_minus": r.t_minus,
        "e_yhat_t_minus": r.e_yhat_t_minus,
        "t_end": r.t_last,
        "e_yhat_t_end": r.e_yhat_t_end,
        "e_yhat_max_after_t": r.e_yhat_max_after,
        "e_y_max_after_t": r.e_y_max_after,
    });
    for (t, e) in &r.at {
        v[format!("e_yhat_at_{t}")] = json!(e);
    }
    for (k, (_, key)) in REL.iter().enumerate() {
        v[*key] = json!(r.first_below[k]);
    }
    v
}

/// `1.9760e-11`, `1.5186e+02`: four decimals, a signed two-digit exponent.
fn num(v: Option<f64>) -> String {
    match v {
        None => "–".to_string(),
        Some(x) if !x.is_finite() => format!("{x}"),
        Some(x) => {
            let s = format!("{x:.4e}");
            match s.split_once('e') {
                Some((m, e)) => {
                    let e: i32 = e.parse().unwrap_or(0);
                    format!("{m}e{}{:02}", if e < 0 { '-' } else { '+' }, e.abs())
                }
                None => s,
            }
        }
    }
}

fn time(v: Option<f64>) -> String {
    v.map_or_else(|| "never".to_string(), |x| format!("{x:.6}"))
}

/// The table's gist for `-q`: E at T− of both protocols and their ratio.
fn one_line(name: &str, p: &Row1, a: &Row1, out: &Path) -> String {
    let ratio = match (p.e_yhat_t_minus, a.e_yhat_t_minus) {
        (Some(x), Some(y)) if x > 0.0 => format!(" (ratio {})", num(Some(y / x))),
        _ => String::new(),
    };
    let status = if p.status != "completed" || a.status != "completed" {
        format!(" (prescribed {}, asymptotic {})", p.status, a.status)
    } else {
        String::new()
    };
    format!(
        "{name}: E_yhat(T-) prescribed {}, asymptotic {}{ratio}{status}; results in {}\n",
        num(p.e_yhat_t_minus),
        num(a.e_yhat_t_minus),
        out.display()
    )
}

fn table(name: &str, t_star: f64, p: &Row1, a: &Row1, out: &Path) -> String {
    use std::fmt::Write as _;
    let mut o = String::new();
    let _ = writeln!(
        o,
        "{name}: prescribed-time vs asymptotic protocol (same scenario, same initial values)"
    );
    let _ = writeln!(o, "  {:<34} {:>20} {:>20}", "", "prescribed", "asymptotic");
    let line = |o: &mut String, label: &str, x: String, y: String| {
        let _ = writeln!(o, "  {label:<34} {x:>20} {y:>20}");
    };
    line(&mut o, "E_y(0)", num(p.e_y0), num(a.e_y0));
    for ((t, x), (_, y)) in p.at.iter().zip(&a.at) {
        line(&mut o, &format!("E_yhat(t = {t})"), num(*x), num(*y));
    }
    line(
        &mut o,
        "E_yhat(T−)",
        num(p.e_yhat_t_minus),
        num(a.e_yhat_t_minus),
    );
    let full = |v: Option<f64>| v.map_or_else(|| "–".to_string(), |x| format!("{x}"));
    line(&mut o, "  at t =", full(p.t_minus), full(a.t_minus));
    line(
        &mut o,
        "E_yhat(t_end)",
        num(p.e_yhat_t_end),
        num(a.e_yhat_t_end),
    );
    for (k, (rel, _)) in REL.iter().enumerate() {
        line(
            &mut o,
            &format!("E_y < {rel:.0e}·E_y(0) first at t"),
            time(p.first_below[k]),
            time(a.first_below[k]),
        );
    }
    line(
        &mut o,
        &format!("max E_yhat for t ≥ T = {t_star}"),
        num(p.e_yhat_max_after),
        num(a.e_yhat_max_after),
    );
    line(
        &mut o,
        &format!("max E_y for t ≥ T = {t_star}"),
        num(p.e_y_max_after),
        num(a.e_y_max_after),
    );
    if let (Some(x), Some(y)) = (p.e_yhat_t_minus, a.e_yhat_t_minus)
        && x > 0.0
    {
        let _ = writeln!(
            o,
            "  E_yhat(T−) asymptotic / prescribed = {}",
            num(Some(y / x))
        );
    }
    if p.status != "completed" || a.status != "completed" {
        let _ = writeln!(
            o,
            "  status: prescribed {}, asymptotic {}",
            p.status, a.status
        );
    }
    let _ = writeln!(
        o,
        "  results in {} (compare.png, compare.svg, compare.json, prescribed/, asymptotic/)",
        out.display()
    );
    o
}

/// `ptbc compare`: the two protocols, or with --vary the variants of one key.
#[derive(Debug, clap::Args)]
pub struct CompareArgs {
    #[command(flatten)]
    pub run: RunArgs,
    /// Instead of the two protocols: the scenario with KEY set to each of V1,V2,... (or
    /// lo:hi:count), E(t) of every variant overlaid (plots/sweep.png) and a table of E(T−),
    /// max E after T and max ‖u‖ per variant (variants.txt, sweep.csv, sweep.json in DIR).
    #[arg(long, value_name = "KEY=V1,V2,...")]
    pub vary: Option<String>,
}

pub fn compare(args: CompareArgs, quiet: bool) -> CliResult {
    let Some(vary) = args.vary else {
        return compare_protocols(args.run, quiet);
    };
    let run = args.run;
    if run.mcap {
        // The variants run in process without result files of their own (sweep.csv holds them).
        return Err(BadInput(
            "--mcap: not with --vary (it records the two protocols' runs)".into(),
        )
        .into());
    }
    if !run.scenario.disturb.is_empty() || run.scenario.no_disturbance {
        return Err(BadInput(
            "--vary: not with --disturb or --no-disturbance (vary disturbance.* keys instead)"
                .into(),
        )
        .into());
    }
    let out = run.out.clone().unwrap_or_else(|| {
        let stem = run
            .scenario
            .scenario
            .as_deref()
            .and_then(Path::file_stem)
            .map_or_else(
                || "paper-example-1".into(),
                |s| s.to_string_lossy().into_owned(),
            );
        PathBuf::from("results").join(format!("{stem}-vary"))
    });
    let sweep = crate::sweep::SweepArgs {
        scenario: run.scenario.scenario,
        set: vec![vary],
        seeds: None,
        jobs: None,
        out: Some(out),
        keep_runs: false,
        resume: false,
        force: run.force,
        no_plots: run.no_plots,
        json: run.json,
    };
    crate::sweep::sweep_as(sweep, quiet, "--vary")
}

fn compare_protocols(args: RunArgs, quiet: bool) -> CliResult {
    let (mut file, origin) = read_file(args.scenario.scenario.as_deref())?;
    apply_disturbance_overrides(
        &mut file,
        args.scenario.no_disturbance,
        &args.scenario.disturb,
    );
    // t = 1 and 2 exactly on the grid, for both protocols alike.
    let p = &file.protocol;
    let eps = p.t_prescribed * (-file.solver.tau_max).exp();
    let t_star = p.t0 + p.t_prescribed;
    let mut added = Vec::new();
    for t in CHECKPOINTS {
        let inside = t > p.t0 && t <= file.solver.t_end && !(t > t_star - eps && t < t_star);
        if inside && !file.solver.checkpoints.contains(&t) {
            file.solver.checkpoints.push(t);
            added.push(t);
        }
    }
    let mut scenarios = Vec::new();
    for kind in [ProtocolKind::Prescribed, ProtocolKind::Asymptotic] {
        let mut f = file.clone();
        f.protocol.kind = kind;
        if kind == ProtocolKind::Asymptotic {
            // The baseline has no window to repeat (protocol.after_T).
            f.protocol.after_t = None;
        }
        let s = Scenario::from_file(f).map_err(|kind| ScenarioError {
            origin: origin.clone(),
            kind,
        })?;
        let clock = Clock::new(&s).map_err(|e| BadInput(e.to_string()))?;
        scenarios.push((kind, s, clock));
    }
    let name = scenarios[0].1.name.clone();
    let out = prepare_out_dir(
        &args,
        Results::Compare {
            prescribed: &scenarios[0].1,
            asymptotic: &scenarios[1].1,
        },
    )?;
    signals::install();
    let tty = std::io::stderr().is_terminal() && !quiet && !args.json;
    let mut statuses = Vec::new();
    for (kind, s, clock) in &scenarios {
        let dir = out.join(kind.as_str());
        tracing::info!(protocol = kind.as_str(), out = %dir.display(), steps = clock.steps(), "simulating");
        let result = crate::simulate::run_in_process(s, clock, &dir, tty, &args);
        let summary = result.with_context(|| format!("{} run of {name}", kind.as_str()))?;
        statuses.push(summary.status);
        if summary.status != Status::Completed {
            break;
        }
    }

    // The table and the figure from the files the two runs wrote.
    let pres = load(&out, ProtocolKind::Prescribed)?;
    let asym = load(&out, ProtocolKind::Asymptotic).ok();
    let status = |i: usize| {
        statuses
            .get(i)
            .map_or("not run", |s| crate::report::status_str(*s))
            .to_string()
    };
    let rp = row_of(&pres.1, pres.0.t_minus, t_star, &status(0));
    let ra = asym.as_ref().map_or_else(
        || Row1 {
            status: status(1),
            at: CHECKPOINTS.iter().map(|&t| (t, None)).collect(),
            ..Default::default()
        },
        |a| row_of(&a.1, a.0.t_minus, t_star, &status(1)),
    );
    let ratio = match (rp.e_yhat_t_minus, ra.e_yhat_t_minus) {
        (Some(x), Some(y)) if x > 0.0 => Some(y / x),
        _ => None,
    };
    let doc = json!({
        "scenario": name,
        "t0": p.t0,
        "T": p.t_prescribed,
        "t_star": t_star,
        "checkpoints_added": added,
        "prescribed": row_json(&rp, "prescribed"),
        "asymptotic": row_json(&ra, "asymptotic"),
        "ratio_e_yhat_t_minus": ratio,
    });
    let text = serde_json::to_string_pretty(&doc).map_err(|e| anyhow!(e))? + "\n";
    let path = out.join("compare.json");
    std::fs::write(&path, &text).with_context(|| format!("writing {}", path.display()))?;
    if let Some(a) = &asym {
        let fig = figure(&pres, a, &rp, &ra);
        crate::plot::write_figure(&fig, &out, "compare")?;
    }
    if args.json {
        out!("{text}");
    } else if quiet {
        out!("{}", one_line(&name, &rp, &ra, &out));
    } else {
        out!("{}", table(&name, t_star, &rp, &ra, &out));
    }
    Ok(match statuses.iter().find(|s| **s != Status::Completed) {
        None if statuses.len() == 2 => ExitCode::SUCCESS,
        Some(Status::Interrupted) => ExitCode::from(signals::exit_code()),
        _ => ExitCode::from(EXIT_FAILED),
    })
}

const PRESCRIBED: RGBColor = RGBColor(25, 25, 25);
const PRESCRIBED_Y: RGBColor = RGBColor(140, 140, 140);
const ASYMPTOTIC: RGBColor = RGBColor(0, 128, 100);
const ASYMPTOTIC_Y: RGBColor = RGBColor(110, 200, 175);

type Loaded = (RunInfo, Metrics, Option<Trajectory>);

/// One protocol's run of the compare directory `dir`, as its files hold it.
fn load(dir: &Path, kind: ProtocolKind) -> Result<Loaded> {
    let dir = dir.join(kind.as_str());
    let info = data::read_info(&dir)?;
    let m = data::read_metrics(&dir.join("metrics.csv"))?;
    let tr = data::read_trajectory(&dir.join("trajectory.csv")).ok();
    Ok((info, m, tr))
}

/// `ptbc plot` of a compare directory: DIR/compare.png and .svg from the files of the two runs,
/// the same bytes `ptbc compare` drew.
pub fn redraw(dir: &Path) -> Result<Vec<PathBuf>> {
    let pres = load(dir, ProtocolKind::Prescribed)?;
    let asym = load(dir, ProtocolKind::Asymptotic)?;
    let t_star = pres.0.t_star;
    let row = |l: &Loaded| {
        let status = l.0.status.as_deref().unwrap_or("unknown");
        row_of(&l.1, l.0.t_minus, t_star, status)
    };
    let fig = figure(&pres, &asym, &row(&pres), &row(&asym));
    crate::plot::write_figure(&fig, dir, "compare")
}

fn figure(p: &Loaded, a: &Loaded, rp: &Row1, ra: &Row1) -> Figure {
    let info = &p.0;
    let trange = figures::time_range(info, Some(&p.1), p.2.as_ref());
    let trange = (
        trange.0,
        trange
            .1
            .max(figures::time_range(&a.0, Some(&a.1), a.2.as_ref()).1),
    );
    let lines = vec![
        figures::log_line(
            &a.1.t,
            &a.1.e_y,
            "asymptotic: E_y (true outputs)",
            ASYMPTOTIC_Y,
            1.3,
        ),
        figures::log_line(
            &p.1.t,
            &p.1.e_y,
            "prescribed: E_y (true outputs)",
            PRESCRIBED_Y,
            1.3,
        ),
        figures::log_line(
            &a.1.t,
            &a.1.e_yhat,
            "asymptotic protocol: E (on ŷ)",
            ASYMPTOTIC,
            1.6,
        ),
        figures::log_line(
            &p.1.t,
            &p.1.e_yhat,
            "prescribed-time protocol: E (on ŷ)",
            PRESCRIBED,
            1.6,
        ),
    ];
    let mut notes = vec![format!(
        "E at T−: prescribed {}, asymptotic {}{}",
        rp.e_yhat_t_minus.map_or("–".into(), |v| human(v, 2)),
        ra.e_yhat_t_minus.map_or("–".into(), |v| human(v, 2)),
        match (rp.e_yhat_t_minus, ra.e_yhat_t_minus) {
            (Some(x), Some(y)) if x > 0.0 => format!(" (ratio {})", human(y / x, 1)),
            _ => String::new(),
        }
    )];
    notes.push(format!(
        "E_y < 10⁻²·E_y(0) first at t = {} s (prescribed), {} s (asymptotic); every grid point of both metrics.csv",
        rp.first_below[0].map_or("never".into(), |v| human(v, 3)),
        ra.first_below[0].map_or("never".into(), |v| human(v, 3)),
    ));
    let e = figures::time_panel(
        info,
        trange,
        (Scale::Log, "E(t) [output units], log"),
        lines,
        notes,
    );
    let mut rows = vec![Row {
        height: 360,
        panels: vec![e],
    }];
    if let (Some(tp), Some(ta)) = (&p.2, &a.2) {
        for k in 0..tp.m.min(ta.m) {
            rows.push(Row {
                height: 300,
                panels: yhat_pair([(&p.0, tp), (&a.0, ta)], k, trange),
            });
        }
    }
    let sub = vec![format!(
        "same scenario and initial values; T = {} s; asymptotic: c(t) ≡ 1 in u, in the observer and in g (the paper's Fig. 3)",
        figures::t_text(info.t_prescribed)
    )];
    Figure {
        title: format!("{} — prescribed-time vs asymptotic protocol", info.name),
        subtitle: sub,
        width: figures::WIDTH,
        rows,
    }
}

/// Component k of ŷ of both protocols side by side, on one y range so that they compare at a
/// glance; the legend on the first pair only.
fn yhat_pair(runs: [(&RunInfo, &Trajectory); 2], k: usize, trange: (f64, f64)) -> Vec<Panel> {
    let lines = runs.map(|(_, tr)| figures::yhat_lines(tr, k, 1.2));
    let yr = figures::linear_range(&lines.concat());
    let captions = ["prescribed-time protocol", "asymptotic protocol (c ≡ 1)"];
    let sub = subscript(k + 1);
    lines
        .into_iter()
        .zip(runs)
        .zip(captions)
        .enumerate()
        .map(|(i, ((mut lines, (info, _)), cap))| {
            let labelled = k == 0 && i == 0;
            lines.extend(figures::onset_markers(info, yr, trange, labelled));
            let mut mk = figures::t_marker(info, yr);
            if !labelled {
                mk.label = None;
            }
            lines.push(mk);
            Panel {
                caption: Some(format!("{cap}: ŷᵢ{sub}")),
                x: figures::t_axis(trange),
                y: Axis {
                    labels: Vec::new(),
                    scale: Scale::Linear,
                    range: yr,
                    desc: format!("ŷᵢ{sub}(t) [output units]"),
                },
                lines,
                legend: k == 0 && i == 0,
                notes: vec![],
            }
        })
        .collect()
}
