//! Figures of a results directory, drawn from its files alone (metrics.csv, trajectory.csv,
//! scenario.toml, summary.json) into DIR/plots/ as PNG and SVG, one per figure of the paper:
//!
//! | file                  | paper       | what                                                   |
//! |-----------------------|-------------|--------------------------------------------------------|
//! | `yhat`                | Fig. 2 / 3  | ŷ_i per component, coloured by group, T marked          |
//! | `observer_error`      | Fig. 4a     | y_i − ŷ_i per component; max_i ‖y_i − ŷ_i‖ (log)        |
//! | `disturbance_error`   | Fig. 4b     | ω_i − ω̂_i per component; max_i ‖ω_i − ω̂_i‖ (log)        |
//! | `consensus_error`     | Fig. 4c     | E and E_y, linear, log, and log–log against T − t       |
//! | `control`             | Fig. 5      | u_i per component; max_i ‖u_i‖ at every grid point      |
//!
//! Per-agent panels use trajectory.csv (the recording points); every metric panel uses every
//! grid point of metrics.csv, thinned per pixel column to its first/min/max/last points. Values
//! are never clamped or smoothed; zeros (and non-finite values) cannot go on a log axis and are
//! left out, and the legend says how many. Output is deterministic: `ptbc plot DIR` rewrites
//! the same bytes.
//!
//! Disturbance onsets after t0 (from scenario.toml) are dashed purple lines in every time
//! panel; the log–log panel states the least-squares slope of log E over the last three decades
//! of T − t before T, and the consensus figure notes every failing sufficient condition.

pub mod data;
mod decimate;
pub mod figures;
pub mod render;
mod text;

use crate::stdout::outln;
use anyhow::{Context, Result, anyhow};
use figures::PerAgent;
use ptbc_numerics::results::write_atomic;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// File stems of the figures, in the paper's order.
pub const FIGURES: [&str; 5] = [
    "yhat",
    "observer_error",
    "disturbance_error",
    "consensus_error",
    "control",
];

pub struct PlotReport {
    pub files: Vec<PathBuf>,
    /// Figures that could not be drawn, and why.
    pub skipped: Vec<String>,
    pub elapsed: Duration,
}

/// Writes `stem.png` and `stem.svg` of `fig` into `dir`.
pub fn write_figure(fig: &render::Figure, dir: &Path, stem: &str) -> Result<Vec<PathBuf>> {
    let t = Instant::now();
    let png = dir.join(format!("{stem}.png"));
    // Complete or absent, also on a full disk.
    write_atomic(&png, &render::png(fig)?).with_context(|| format!("writing {}", png.display()))?;
    let t_png = t.elapsed();
    let svg = dir.join(format!("{stem}.svg"));
    write_atomic(&svg, render::svg(fig)?.as_bytes())
        .with_context(|| format!("writing {}", svg.display()))?;
    tracing::debug!(
        "{stem}: png {:.1} ms, svg {:.1} ms",
        t_png.as_secs_f64() * 1e3,
        (t.elapsed() - t_png).as_secs_f64() * 1e3
    );
    Ok(vec![png, svg])
}

/// Draws every figure of the results in `dir` into `dir/plots/`.
pub fn plot_dir(dir: &Path) -> Result<PlotReport> {
    let start = Instant::now();
    if !dir.is_dir() {
        return Err(anyhow!("{}: not a results directory", dir.display()));
    }
    let info = data::read_info(dir)?;
    let metrics = data::read_metrics(&dir.join("metrics.csv"));
    let traj = data::read_trajectory(&dir.join("trajectory.csv"));
    if let (Err(a), Err(b)) = (&metrics, &traj) {
        return Err(anyhow!("{}: nothing to plot: {a:#}; {b:#}", dir.display()));
    }
    let metrics = metrics.map_err(|e| format!("{e:#}"));
    let traj = traj.map_err(|e| format!("{e:#}"));
    let out = dir.join("plots");
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let m = metrics.as_ref().ok().filter(|m| !m.is_empty());
    let tr = traj.as_ref().ok().filter(|t| !t.agents.is_empty());
    let trange = figures::time_range(&info, m, tr);
    let mut report = PlotReport {
        files: Vec::new(),
        skipped: Vec::new(),
        elapsed: Duration::ZERO,
    };
    tracing::debug!(
        "plot data read in {:.1} ms",
        start.elapsed().as_secs_f64() * 1e3
    );
    for stem in FIGURES {
        let per_agent = match stem {
            "yhat" => Some(PerAgent::Yhat),
            "observer_error" => Some(PerAgent::ObserverError),
            "disturbance_error" => Some(PerAgent::DisturbanceError),
            "control" => Some(PerAgent::Control),
            _ => None,
        };
        let fig = match (stem, tr, m, per_agent) {
            ("consensus_error", _, Some(m), _) => {
                Some(figures::consensus_error(&info, m, tr, trange))
            }
            (_, Some(t), _, Some(p)) => Some(figures::per_agent(p, &info, t, m, trange)),
            _ => None,
        };
        match fig {
            Some(mut f) => {
                let torn = m.map_or(0, |m| m.skipped) + tr.map_or(0, |t| t.skipped);
                if torn > 0 {
                    f.subtitle.push(format!(
                        "{torn} unreadable line{} of metrics.csv/trajectory.csv skipped (torn by a killed run)",
                        if torn == 1 { "" } else { "s" }
                    ));
                }
                report.files.extend(write_figure(&f, &out, stem)?)
            }
            None => {
                // No stale figure of an earlier run may stay beside the new ones.
                for ext in ["png", "svg"] {
                    let _ = std::fs::remove_file(out.join(format!("{stem}.{ext}")));
                }
                let (file, read) = if stem == "consensus_error" {
                    ("metrics.csv", metrics.as_ref().map(|_| ()))
                } else {
                    ("trajectory.csv", traj.as_ref().map(|_| ()))
                };
                let why = if !dir.join(file).is_file() {
                    format!("{} has no {file}", dir.display())
                } else {
                    match read {
                        Err(e) => e.clone(),
                        Ok(()) => format!("{file} has no rows"),
                    }
                };
                report.skipped.push(format!("{stem}: {why}"));
            }
        }
    }
    report.elapsed = start.elapsed();
    Ok(report)
}

/// After `ptbc simulate` / `ptbc run`: draws what the run wrote; a plotting problem is reported
/// but never changes the run's outcome. After a run that `failed`, figures are drawn as far as
/// its files allow, and what cannot be drawn is only logged (the run's error says what
/// happened, once).
pub fn after_run(dir: &Path, failed: bool) {
    let warn = |msg: String| {
        if failed {
            tracing::info!("{msg}");
        } else {
            tracing::warn!("{msg}");
        }
    };
    match plot_dir(dir) {
        Ok(r) => {
            for s in &r.skipped {
                warn(format!("figure not drawn: {s}"));
            }
            tracing::info!(
                "{} figures in {} ({:.0} ms)",
                r.files.len() / 2,
                dir.join("plots").display(),
                r.elapsed.as_secs_f64() * 1e3
            );
        }
        Err(e) => warn(format!("plots not written: {e:#}")),
    }
}

#[derive(Debug, clap::Args)]
pub struct PlotArgs {
    /// Results directory of `ptbc simulate` or `ptbc run`, one half of a `ptbc compare`
    /// directory, or a whole one (both halves and compare.png).
    pub dir: PathBuf,
}

/// `ptbc plot DIR`: the figures of a run, or of both runs of a compare directory and their
/// comparison.
pub fn plot_command(args: PlotArgs, quiet: bool) -> crate::error::CliResult {
    let dir = &args.dir;
    let bad = |why: &str| -> crate::error::CliResult {
        Err(crate::error::BadInput(format!("{}: {why}", dir.display())).into())
    };
    if dir.exists() && !dir.is_dir() {
        return bad("not a directory (give the results directory of a run)");
    }
    if dir.join("sweep.json").is_file() {
        return plot_sweep(dir, quiet);
    }
    let compare = dir.join("compare.json").is_file();
    let runs: Vec<PathBuf> = if compare {
        vec![dir.join("prescribed"), dir.join("asymptotic")]
    } else {
        vec![dir.clone()]
    };
    for run in &runs {
        if let Some(why) = not_plottable(run) {
            return Err(crate::error::BadInput(if compare {
                format!(
                    "{} holds compare.json of `ptbc compare`, but {why}",
                    dir.display()
                )
            } else {
                why
            })
            .into());
        }
    }
    let mut files = Vec::new();
    for run in &runs {
        let r = plot_dir(run)?;
        for s in &r.skipped {
            eprintln!("warning: figure not drawn: {s}");
        }
        files.extend(r.files);
    }
    if compare {
        files.extend(crate::compare::redraw(dir)?);
    }
    if quiet {
        let at = if compare {
            format!(
                "{}/{{prescribed,asymptotic}}/plots and {}",
                dir.display(),
                dir.display()
            )
        } else {
            dir.join("plots").display().to_string()
        };
        outln!("{} figures (PNG and SVG) in {at}", files.len() / 2);
    } else {
        for f in &files {
            outln!("{}", f.display());
        }
    }
    Ok(if files.is_empty() {
        std::process::ExitCode::from(crate::error::EXIT_FAILED)
    } else {
        std::process::ExitCode::SUCCESS
    })
}

/// Why the figures of the run in `dir` cannot be drawn at all, starting with `dir` (a missing
/// figure is a warning).
fn not_plottable(dir: &Path) -> Option<String> {
    let has = |f: &str| dir.join(f).is_file();
    let why = if !dir.is_dir() {
        "no such directory"
    } else if !has("metrics.csv") && !has("trajectory.csv") {
        "not a results directory: it has no metrics.csv and no trajectory.csv"
    } else if !has("scenario.toml") && !has("summary.json") {
        "no scenario.toml and no summary.json, so the scenario's T is unknown"
    } else {
        return None;
    };
    Some(format!("{}: {why}", dir.display()))
}

/// `ptbc plot DIR` of a `ptbc sweep` directory: its figures from sweep.json, sweep.csv and
/// sweep_series.csv.
fn plot_sweep(dir: &Path, quiet: bool) -> crate::error::CliResult {
    let files = crate::sweep::figures::draw(dir)?;
    if quiet {
        outln!(
            "{} figures (PNG and SVG) in {}",
            files.len() / 2,
            dir.join("plots").display()
        );
    } else {
        for f in &files {
            outln!("{}", f.display());
        }
    }
    Ok(std::process::ExitCode::SUCCESS)
}
