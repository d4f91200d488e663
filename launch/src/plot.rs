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

pub mod data;
mod decimate;
pub mod figures;
pub mod render;
mod text;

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
                let why = if stem == "consensus_error" {
                    match &metrics {
                        Err(e) => e.clone(),
                        Ok(_) => "metrics.csv has no rows".into(),
                    }
                } else {
                    match &traj {
                        Err(e) => e.clone(),
                        Ok(_) => "trajectory.csv has no rows".into(),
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
    /// Results directory of `ptbc simulate`, `ptbc run` or one half of `ptbc compare`.
    pub dir: PathBuf,
}

/// `ptbc plot DIR`.
pub fn plot_command(args: PlotArgs, quiet: bool) -> crate::error::CliResult {
    if !args.dir.join("metrics.csv").is_file() && !args.dir.join("trajectory.csv").is_file() {
        return Err(crate::error::BadInput(format!(
            "{}: no metrics.csv or trajectory.csv (not a results directory)",
            args.dir.display()
        ))
        .into());
    }
    let r = plot_dir(&args.dir)?;
    for s in &r.skipped {
        eprintln!("warning: figure not drawn: {s}");
    }
    if !quiet {
        for f in &r.files {
            println!("{}", f.display());
        }
    }
    Ok(if r.files.is_empty() {
        std::process::ExitCode::from(crate::error::EXIT_FAILED)
    } else {
        std::process::ExitCode::SUCCESS
    })
}
