//! The figures of a sweep directory, drawn from sweep.json, sweep.csv and sweep_series.csv
//! alone into DIR/plots/ (PNG and SVG, the style of the run figures):
//!
//! | file            | when                 | what                                                 |
//! |-----------------|----------------------|------------------------------------------------------|
//! | `sweep`         | one swept key        | E(t) of every value overlaid (log, T marked); E(T−) and max ‖u‖ against the key |
//! | `sweep_seeds`   | --seeds              | histograms of E(T−) (log bins) and of the first time E_y < 1e-6·E_y(0), T marked |
//! | `sweep_heatmap` | two swept keys       | E(T−) over the grid of both keys, log colour scale  |

use super::series::{self, Series};
use super::table::{self, RowRecord};
use super::{CSV, JSON, SERIES};
use crate::plot::figures::{self as pf, GREY, WIDTH};
use crate::plot::render::{Axis, Figure, Line, Panel, Row, Scale, human};
use anyhow::{Context, Result, anyhow};
use plotters::prelude::RGBColor;
use ptbc_numerics::sweep::SweepPlan;
use serde_json::Value;
use std::path::{Path, PathBuf};

/// Figure stems a sweep may write.
pub const FIGURES: [&str; 3] = ["sweep", "sweep_seeds", "sweep_heatmap"];

/// Most runs whose E(t) the overlay draws (and the sweep keeps in memory).
const MAX_OVERLAY: usize = 64;

/// Whether the sweep keeps each run's E(t): one swept key, no seeds, few runs.
pub fn wants_overlay(plan: &SweepPlan) -> bool {
    plan.axes.len() == 1 && plan.seeds.is_none() && plan.len() <= MAX_OVERLAY
}

struct Sweep {
    name: String,
    keys: Vec<String>,
    seeded: bool,
    rows: Vec<RowRecord>,
    series: Vec<Series>,
}

fn read(dir: &Path) -> Result<Sweep> {
    let doc: Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join(JSON))
            .with_context(|| format!("reading {}", dir.join(JSON).display()))?,
    )
    .map_err(|e| anyhow!("{}: {e}", dir.join(JSON).display()))?;
    let keys: Vec<String> = doc["keys"]
        .as_array()
        .map(|a| {
            a.iter()
                .filter_map(|k| k["key"].as_str().map(String::from))
                .collect()
        })
        .unwrap_or_default();
    let (_, rows, _) = table::read(&dir.join(CSV), keys.len())?;
    Ok(Sweep {
        name: doc["scenario"].as_str().unwrap_or("sweep").to_string(),
        seeded: !doc["seeds"].is_null(),
        series: series::read(&dir.join(SERIES))?,
        keys,
        rows,
    })
}

/// Draws the figures of the sweep in `dir` into `dir/plots/`; returns the files.
pub fn draw(dir: &Path) -> Result<Vec<PathBuf>> {
    let s = read(dir)?;
    let out = dir.join("plots");
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let mut files = Vec::new();
    let mut figs = Vec::new();
    if s.keys.len() == 1 && !s.seeded {
        figs.push(("sweep", one_key(&s)));
    }
    if s.seeded {
        figs.push(("sweep_seeds", seeds(&s)));
    }
    if s.keys.len() == 2 && !s.seeded {
        figs.push(("sweep_heatmap", heatmap(&s)));
    }
    for stem in FIGURES {
        if !figs.iter().any(|(s, _)| *s == stem) {
            for ext in ["png", "svg"] {
                let _ = std::fs::remove_file(out.join(format!("{stem}.{ext}")));
            }
        }
    }
    for (stem, fig) in figs {
        files.extend(crate::plot::write_figure(&fig, &out, stem)?);
    }
    Ok(files)
}

/// Blue to red through purple, by position f in [0, 1].
fn ramp(f: f64) -> RGBColor {
    let stops = [
        (68.0, 1.0, 84.0),
        (59.0, 82.0, 139.0),
        (33.0, 145.0, 140.0),
        (94.0, 201.0, 98.0),
        (253.0, 231.0, 37.0),
    ];
    let f = f.clamp(0.0, 1.0) * (stops.len() - 1) as f64;
    let i = (f.floor() as usize).min(stops.len() - 2);
    let (a, b) = (stops[i], stops[i + 1]);
    let w = f - i as f64;
    let mix = |x: f64, y: f64| (x + (y - x) * w).round() as u8;
    RGBColor(mix(a.0, b.0), mix(a.1, b.1), mix(a.2, b.2))
}

/// The values of a key as numbers, when every one is a number; else their positions.
fn positions(values: &[&str]) -> (Vec<f64>, bool) {
    let nums: Option<Vec<f64>> = values.iter().map(|v| v.parse::<f64>().ok()).collect();
    match nums {
        Some(v) => (v, true),
        None => ((0..values.len()).map(|i| i as f64).collect(), false),
    }
}

fn t_line(t: f64, y: (f64, f64), label: Option<String>) -> Line {
    Line {
        label,
        color: GREY,
        width: 1.2,
        dashed: true,
        segs: vec![vec![(t, y.0), (t, y.1)]],
    }
}

fn one_key(s: &Sweep) -> Figure {
    let key = &s.keys[0];
    let count = s.rows.len();
    let mut lines = Vec::new();
    let (mut tlo, mut thi) = (f64::INFINITY, f64::NEG_INFINITY);
    for (i, r) in s.rows.iter().enumerate() {
        let Some(ser) = s.series.iter().find(|x| x.row == r.row) else {
            continue;
        };
        if let (Some(a), Some(b)) = (ser.t.first(), ser.t.last()) {
            tlo = tlo.min(*a);
            thi = thi.max(*b);
        }
        let f = if count <= 1 {
            0.0
        } else {
            i as f64 / (count - 1) as f64
        };
        let label = format!("{key} = {}", r.values[0]);
        lines.push(pf::log_line(
            &ser.t,
            &ser.e_yhat,
            &label,
            ramp(f * 0.9),
            1.4,
        ));
    }
    if !tlo.is_finite() {
        (tlo, thi) = (0.0, 1.0);
    }
    let yr = pf::log_range(&lines);
    let mut stars: Vec<f64> = s.rows.iter().map(|r| r.t_star).collect();
    stars.sort_by(f64::total_cmp);
    stars.dedup();
    for (i, t) in stars.iter().enumerate() {
        let label = (i == 0).then(|| {
            if stars.len() == 1 {
                format!("prescribed time T = {} s", pf::t_text(*t))
            } else {
                "prescribed time of each run".to_string()
            }
        });
        lines.push(t_line(*t, yr, label));
    }
    let overlay = Panel {
        caption: Some(format!("E(t) on ŷ of every value of {key}")),
        x: pf::t_axis((tlo, thi)),
        y: pf::e_log_axis(yr),
        lines,
        legend: true,
        notes: if s.series.is_empty() {
            vec![
                "no E(t) kept (sweep_series.csv is written for one key and at most 64 runs)".into(),
            ]
        } else {
            vec![]
        },
    };
    let values: Vec<&str> = s.rows.iter().map(|r| r.values[0].as_str()).collect();
    let (x, numeric) = positions(&values);
    let against = |metric: &str, pick: fn(&RowRecord) -> Option<f64>, desc: &str| {
        let v: Vec<f64> = s.rows.iter().map(|r| pick(r).unwrap_or(f64::NAN)).collect();
        let mut l = pf::log_line(&x, &v, metric, pf::E_YHAT, 1.6);
        l.label = None;
        let mut dots: Vec<Line> = x
            .iter()
            .zip(&v)
            .filter(|(_, v)| v.is_finite() && **v > 0.0)
            .map(|(x, v)| Line {
                label: None,
                color: pf::E_YHAT,
                width: 5.0,
                dashed: false,
                segs: vec![vec![(*x, v.log10()), (*x, v.log10())]],
            })
            .collect();
        dots.push(l);
        let yr = pf::log_range(&dots);
        let (lo, hi) = x
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
                (a.min(*v), b.max(*v))
            });
        // Values that are not numbers stand at their positions, named by the ticks.
        let pad = if hi > lo && numeric {
            0.05 * (hi - lo)
        } else {
            0.5
        };
        Panel {
            caption: Some(format!("{desc} against {key}")),
            x: Axis {
                labels: if numeric {
                    Vec::new()
                } else {
                    values.iter().map(|v| v.to_string()).collect()
                },
                scale: Scale::Linear,
                range: (lo - pad, hi + pad),
                desc: key.clone(),
            },
            y: Axis {
                labels: Vec::new(),
                scale: Scale::Log,
                range: yr,
                desc: format!("{desc}, log"),
            },
            lines: dots,
            legend: false,
            notes: vec![],
        }
    };
    let row2 = vec![
        against(
            "E(T−)",
            |r| r.metrics.consensus.e_yhat_t_minus,
            "E(T−) on ŷ",
        ),
        against("max ‖u‖", |r| r.metrics.control_max, "max ‖u‖"),
    ];
    Figure {
        title: format!("{} — sweep of {key}", s.name),
        subtitle: vec![format!(
            "{count} runs in process; E(t) thinned per pixel column (first, min, max, last)"
        )],
        width: WIDTH,
        rows: vec![
            Row {
                height: 380,
                panels: vec![overlay],
            },
            Row {
                height: 300,
                panels: row2,
            },
        ],
    }
}

/// A histogram as a step outline over `bins` equal bins of [lo, hi].
fn histogram(v: &[f64], lo: f64, hi: f64, bins: usize) -> (Vec<(f64, f64)>, f64) {
    let mut counts = vec![0usize; bins];
    let w = (hi - lo) / bins as f64;
    for &x in v {
        let i = (((x - lo) / w).floor().max(0.0) as usize).min(bins - 1);
        counts[i] += 1;
    }
    let mut pts = vec![(lo, 0.0)];
    for (i, c) in counts.iter().enumerate() {
        let (a, b) = (lo + w * i as f64, lo + w * (i + 1) as f64);
        pts.push((a, *c as f64));
        pts.push((b, *c as f64));
    }
    pts.push((hi, 0.0));
    let top = counts.iter().copied().max().unwrap_or(0) as f64;
    (pts, top)
}

fn histogram_panel(
    caption: String,
    desc: &str,
    v: &[f64],
    scale_log: bool,
    marks: &[f64],
    notes: Vec<String>,
) -> Panel {
    let mut lo = v.iter().copied().fold(f64::INFINITY, f64::min);
    let mut hi = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    for m in marks {
        lo = lo.min(*m);
        hi = hi.max(*m);
    }
    if !lo.is_finite() {
        (lo, hi) = (0.0, 1.0);
    }
    if hi - lo < 1e-12 * hi.abs().max(1.0) {
        let d = if scale_log {
            0.5
        } else {
            0.01 * hi.abs().max(1e-3)
        };
        (lo, hi) = (lo - d, hi + d);
    }
    let (pts, top) = histogram(v, lo, hi, 30);
    let yr = (0.0, (top * 1.1).max(1.0));
    let mut lines = vec![Line {
        label: Some(format!("{} runs", v.len())),
        color: pf::E_YHAT,
        width: 1.6,
        dashed: false,
        segs: vec![pts],
    }];
    for (i, m) in marks.iter().enumerate() {
        lines.push(t_line(
            *m,
            yr,
            (i == 0).then(|| format!("T = {} s", pf::t_text(*m))),
        ));
    }
    Panel {
        caption: Some(caption),
        x: Axis {
            labels: Vec::new(),
            scale: if scale_log { Scale::Log } else { Scale::Linear },
            range: (lo, hi),
            desc: desc.into(),
        },
        y: Axis {
            labels: Vec::new(),
            scale: Scale::Linear,
            range: yr,
            desc: "runs".into(),
        },
        lines,
        legend: true,
        notes,
    }
}

fn seeds(s: &Sweep) -> Figure {
    let done: Vec<&RowRecord> = s.rows.iter().filter(|r| r.status == "completed").collect();
    let e: Vec<f64> = done
        .iter()
        .filter_map(|r| r.metrics.consensus.e_yhat_t_minus)
        .filter(|v| *v > 0.0 && v.is_finite())
        .map(f64::log10)
        .collect();
    let first: Vec<f64> = done
        .iter()
        .filter_map(|r| r.metrics.consensus.first_below_1e6)
        .collect();
    let never = done.len() - first.len();
    let mut stars: Vec<f64> = done.iter().map(|r| r.t_star).collect();
    stars.sort_by(f64::total_cmp);
    stars.dedup();
    let late = done
        .iter()
        .filter(|r| {
            r.metrics
                .consensus
                .first_below_1e6
                .is_none_or(|t| t > r.t_star)
        })
        .count();
    let emax = done
        .iter()
        .filter_map(|r| r.metrics.consensus.e_yhat_t_minus)
        .fold(f64::NEG_INFINITY, f64::max);
    let p1 = histogram_panel(
        "E(T−) on ŷ of every run".into(),
        "E(T−) [output units], log",
        &e,
        true,
        &[],
        vec![format!(
            "largest E(T−) {}",
            if emax.is_finite() {
                human(emax, 2)
            } else {
                "–".into()
            }
        )],
    );
    let p2 = histogram_panel(
        "first time E_y < 10⁻⁶·E_y(0)".into(),
        "t [s]",
        &first,
        false,
        &stars,
        vec![format!(
            "{late} of {} runs not below 10⁻⁶·E_y(0) by T ({never} never)",
            done.len()
        )],
    );
    Figure {
        title: format!("{} — Monte Carlo over {} seeds", s.name, s.rows.len()),
        subtitle: vec![format!(
            "{} completed runs; initial values drawn per seed",
            done.len()
        )],
        width: WIDTH,
        rows: vec![Row {
            height: 340,
            panels: vec![p1, p2],
        }],
    }
}

fn heatmap(s: &Sweep) -> Figure {
    let mut kx: Vec<&str> = Vec::new();
    let mut ky: Vec<&str> = Vec::new();
    for r in &s.rows {
        if !kx.contains(&r.values[1].as_str()) {
            kx.push(&r.values[1]);
        }
        if !ky.contains(&r.values[0].as_str()) {
            ky.push(&r.values[0]);
        }
    }
    let logs: Vec<f64> = s
        .rows
        .iter()
        .filter_map(|r| r.metrics.consensus.e_yhat_t_minus)
        .filter(|v| *v > 0.0 && v.is_finite())
        .map(f64::log10)
        .collect();
    let lo = logs.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = logs.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let (lo, hi) = if lo.is_finite() {
        (lo.floor(), hi.ceil().max(lo.floor() + 1.0))
    } else {
        (0.0, 1.0)
    };
    let mut lines = Vec::new();
    // Cells as stacks of thick horizontal strokes: the figure model has lines only.
    const STROKES: usize = 48;
    for r in &s.rows {
        let (Some(i), Some(j)) = (
            kx.iter().position(|v| *v == r.values[1]),
            ky.iter().position(|v| *v == r.values[0]),
        ) else {
            continue;
        };
        let color = match r
            .metrics
            .consensus
            .e_yhat_t_minus
            .filter(|v| *v > 0.0 && v.is_finite())
        {
            Some(v) => ramp((v.log10() - lo) / (hi - lo)),
            None => RGBColor(200, 200, 200),
        };
        let segs = (0..STROKES)
            .map(|k| {
                let y = j as f64 - 0.5 + (k as f64 + 0.5) / STROKES as f64;
                vec![(i as f64 - 0.5, y), (i as f64 + 0.5, y)]
            })
            .collect();
        lines.push(Line {
            label: None,
            color,
            width: 4.0,
            dashed: false,
            segs,
        });
    }
    for k in 0..=4 {
        let v = lo + (hi - lo) * k as f64 / 4.0;
        lines.push(Line {
            label: Some(format!("E(T−) = {}", human(10f64.powf(v), 1))),
            color: ramp(k as f64 / 4.0),
            width: 6.0,
            dashed: false,
            segs: vec![],
        });
    }
    let notes = vec!["grey: no E(T−) (failed run)".to_string()];
    let panel = Panel {
        caption: Some(format!(
            "E(T−) on ŷ over {} × {}, log colour",
            s.keys[1], s.keys[0]
        )),
        x: Axis {
            labels: kx.iter().map(|v| v.to_string()).collect(),
            scale: Scale::Linear,
            range: (-0.5, kx.len() as f64 - 0.5),
            desc: s.keys[1].clone(),
        },
        y: Axis {
            labels: ky.iter().map(|v| v.to_string()).collect(),
            scale: Scale::Linear,
            range: (-0.5, ky.len() as f64 - 0.5),
            desc: s.keys[0].clone(),
        },
        lines,
        legend: true,
        notes,
    };
    Figure {
        title: format!("{} — sweep of {} and {}", s.name, s.keys[0], s.keys[1]),
        subtitle: vec![format!("{} runs", s.rows.len())],
        width: WIDTH,
        rows: vec![Row {
            height: 460,
            panels: vec![panel],
        }],
    }
}
