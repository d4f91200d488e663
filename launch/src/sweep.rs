//! `ptbc sweep`: one scenario over a grid of settings (`--set KEY=V1,V2,...`, the cross
//! product of several) and of seeds (`--seeds A..B`, a Monte Carlo over the initial values),
//! every combination validated first, then run in process on `--jobs` threads with the code
//! of `ptbc simulate`. Results: DIR/sweep.csv (one row per run, in combination order, written
//! as runs finish), DIR/sweep.json (arguments, base scenario, min/median/max per metric,
//! failures with reasons) and figures in DIR/plots/. No per-run files unless --keep-runs
//! (`DIR/runs/<row>/` as `ptbc simulate` writes it). Ctrl-C keeps the finished rows; `--resume`
//! runs only the rows a directory lacks.

mod exec;
pub mod figures;
pub mod plan;
pub mod series;
pub mod table;

use crate::error::{BadInput, CliResult, EXIT_FAILED};
use crate::stdout::{out, outln};
use anyhow::{Context, Result, anyhow};
use ptbc_runtime::signals;
use serde_json::{Value, json};
use std::fs::OpenOptions;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use table::RowRecord;

// The field docs are the --help text, written as a user reads it (`<file stem>`, `edges[0]`).
#[allow(rustdoc::invalid_html_tags, rustdoc::broken_intra_doc_links)]
#[derive(Debug, clap::Args)]
pub struct SweepArgs {
    /// Scenario file (TOML). Default: the paper's Example 1.
    pub scenario: Option<PathBuf>,
    /// Sweep a scenario key (dotted path, e.g. protocol.T, initial.x_range,
    /// network.edges[0].weight) over values V1,V2,... or lo:hi:count evenly spaced values;
    /// several --set form the cross product (repeatable).
    #[arg(long = "set", value_name = "KEY=V1,V2,...|KEY=lo:hi:count")]
    pub set: Vec<String>,
    /// One run per seed A, A+1, ..., B (both included) of initial.seed: new initial values
    /// for every run (Monte Carlo), for every combination of the --set values.
    #[arg(long, value_name = "A..B")]
    pub seeds: Option<String>,
    /// Runs at a time. Default: the number of cores.
    #[arg(long, short)]
    pub jobs: Option<usize>,
    /// Results directory. Default: results/<file stem>-sweep (the example:
    /// results/paper-example-1-sweep).
    #[arg(long, short)]
    pub out: Option<PathBuf>,
    /// Also write every run's result files into DIR/runs/<row>/ (as `ptbc simulate` does).
    #[arg(long)]
    pub keep_runs: bool,
    /// Continue the sweep in DIR: run only the rows sweep.csv lacks (same arguments).
    #[arg(long, conflicts_with = "force")]
    pub resume: bool,
    /// Replace the sweep in DIR.
    #[arg(long)]
    pub force: bool,
    /// Do not draw DIR/plots/ at the end (`ptbc plot DIR` draws them later).
    #[arg(long)]
    pub no_plots: bool,
    /// Print sweep.json on stdout instead of the summary.
    #[arg(long)]
    pub json: bool,
}

const CSV: &str = "sweep.csv";
const JSON: &str = "sweep.json";
const SERIES: &str = "sweep_series.csv";

/// Writes `path` through a temporary name and a rename: it is whole or absent.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let name = path
        .file_name()
        .map_or_else(String::new, |n| n.to_string_lossy().into_owned());
    let tmp = path.with_file_name(format!(".{name}.tmp"));
    std::fs::write(&tmp, bytes).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))
}

pub fn sweep(args: SweepArgs, quiet: bool) -> CliResult {
    sweep_as(args, quiet, "--set")
}

/// The sweep of `args`; `flag` is how the command line named the swept keys (`--set`, or
/// `--vary` for `ptbc compare`, which prints a table of the variants).
pub fn sweep_as(args: SweepArgs, quiet: bool, flag: &str) -> CliResult {
    let prepared = plan::prepare(
        args.scenario.as_deref(),
        &args.set,
        args.seeds.as_deref(),
        flag,
    )?;
    let keys: Vec<String> = prepared
        .plan
        .axes
        .iter()
        .map(|a| a.key.as_str().to_string())
        .collect();
    let out = out_dir(&args, &prepared.base.name)?;
    let definition = definition(&args, &prepared);
    let earlier = earlier_rows(&args, &out, &keys, &definition)?;
    let todo: Vec<usize> = (0..prepared.runs.len())
        .filter(|r| earlier.binary_search_by_key(r, |e| e.row).is_err())
        .collect();
    let jobs = args
        .jobs
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, usize::from));
    if jobs == 0 {
        return Err(BadInput("--jobs 0: at least one job".into()).into());
    }
    tracing::info!(
        runs = prepared.runs.len(),
        to_run = todo.len(),
        jobs,
        out = %out.display(),
        "sweeping {}",
        prepared.base.name
    );
    let csv_path = out.join(CSV);
    let mut csv = if earlier.is_empty() {
        std::fs::write(&csv_path, table::header(&keys) + "\n")
            .with_context(|| format!("writing {}", csv_path.display()))?;
        OpenOptions::new().append(true).open(&csv_path)
    } else {
        OpenOptions::new().append(true).open(&csv_path)
    }
    .with_context(|| format!("opening {}", csv_path.display()))?;
    write_json(&out, &definition, &earlier, "running", None)?;
    signals::install();
    let overlay = figures::wants_overlay(&prepared.plan);
    let base = &prepared.base;
    let work = exec::Work {
        runs: &prepared.runs,
        todo,
        n_keys: keys.len(),
        jobs,
        keep: args.keep_runs.then(|| out.join("runs")),
        series: overlay.then_some((base.protocol.t0, base.solver.t_end)),
        quiet: quiet || args.json,
    };
    let done = exec::execute(&work, &mut csv, &csv_path)?;
    drop(csv);
    let interrupted = signals::received().is_some() || done.interrupted > 0;
    let mut rows = earlier;
    rows.extend(done.rows);
    rows.sort_by_key(|r| r.row);
    write_rows(&out, &keys, &rows, overlay.then_some(done.series))?;
    let rate = work.todo.len().saturating_sub(done.interrupted) as f64
        / done.elapsed.as_secs_f64().max(1e-9);
    let status = if interrupted {
        "interrupted"
    } else {
        "completed"
    };
    let timing = json!({
        "runs_this_time": rows.len().saturating_sub(prepared.runs.len() - work.todo.len()),
        "wall_time_s": done.elapsed.as_secs_f64(),
        "runs_per_s": rate,
        "jobs": jobs,
    });
    let doc = write_json(&out, &definition, &rows, status, Some(timing))?;
    if !args.no_plots {
        match figures::draw(&out) {
            Ok(files) => tracing::info!(
                "{} figures in {}",
                files.len() / 2,
                out.join("plots").display()
            ),
            Err(e) => tracing::warn!("sweep figures not drawn: {e:#}"),
        }
    }
    if flag == "--vary" {
        let text = variants_table(&keys[0], &rows, &out, !args.no_plots);
        write_atomic(&out.join("variants.txt"), text.as_bytes())?;
        if args.json {
            outln!(
                "{}",
                serde_json::to_string_pretty(&doc).map_err(|e| anyhow!(e))?
            );
        } else {
            out!("{text}");
        }
    } else {
        report(&args, &doc, &out, quiet)?;
    }
    let failed = rows.iter().any(|r| r.status != "completed");
    Ok(if interrupted {
        ExitCode::from(signals::exit_code())
    } else if failed {
        ExitCode::from(EXIT_FAILED)
    } else {
        ExitCode::SUCCESS
    })
}

/// sweep.csv once more, whole and in combination order (a resumed sweep appended out of
/// order), and with `series` the E(t) of the runs beside those of earlier ones.
fn write_rows(
    out: &Path,
    keys: &[String],
    rows: &[RowRecord],
    series: Option<Vec<series::Series>>,
) -> Result<()> {
    let mut text = table::header(keys) + "\n";
    for r in rows {
        text.push_str(&table::line(r));
    }
    write_atomic(&out.join(CSV), text.as_bytes())?;
    if let Some(new) = series {
        let mut all = series::read(&out.join(SERIES)).unwrap_or_default();
        all.retain(|s| new.iter().all(|d| d.row != s.row));
        all.extend(new);
        all.sort_by_key(|s| s.row);
        series::write(&out.join(SERIES), &all)?;
    }
    Ok(())
}

/// `ptbc compare --vary`: E(T−), max E after T and max ‖u‖ of every variant.
fn variants_table(key: &str, rows: &[RowRecord], out: &Path, plots: bool) -> String {
    use std::fmt::Write as _;
    let num = |v: Option<f64>| v.map_or_else(|| "–".to_string(), |x| format!("{x:.4e}"));
    let width = rows
        .iter()
        .map(|r| r.values[0].len())
        .max()
        .unwrap_or(0)
        .max(key.len());
    let mut o = String::new();
    let _ = writeln!(
        o,
        "  {key:<width$}  {:>11}  {:>11}  {:>11}  {:>11}  status",
        "E_yhat(T−)", "E_y(T−)", "max E after T", "max ‖u‖"
    );
    for r in rows {
        let m = &r.metrics;
        let _ = writeln!(
            o,
            "  {:<width$}  {:>11}  {:>11}  {:>13}  {:>11}  {}",
            r.values[0],
            num(m.consensus.e_yhat_t_minus),
            num(m.consensus.e_y_t_minus),
            num(m.consensus.e_yhat_max_after_t),
            num(m.control_max),
            r.status
        );
    }
    let _ = writeln!(
        o,
        "  (max E after T: of E on ŷ; results in {}: sweep.csv, sweep.json, variants.txt{})",
        out.display(),
        if plots { ", plots/sweep.png" } else { "" }
    );
    o
}

/// What identifies a sweep for --resume: the base scenario resolved, the swept keys with
/// their values, the seeds.
fn definition(args: &SweepArgs, p: &plan::Prepared) -> Value {
    json!({
        "scenario": p.base.name,
        "origin": p.doc.origin,
        "arguments": {
            "scenario": args.scenario.as_ref().map(|s| s.display().to_string()),
            "set": args.set,
            "seeds": args.seeds,
            "keep_runs": args.keep_runs,
        },
        "keys": p.plan.axes.iter().map(|a| json!({
            "key": a.key.as_str(),
            "values": a.values.iter().map(|v| v.text.clone()).collect::<Vec<_>>(),
        })).collect::<Vec<_>>(),
        "seeds": p.plan.seeds.map(|(a, b)| json!([a, b])),
        "runs": p.runs.len(),
        "base_scenario": p.base.resolved_toml(),
    })
}

/// The results directory, refused (exit 2) when it is not a directory or holds another sweep
/// (without --resume or --force).
fn out_dir(args: &SweepArgs, name: &str) -> Result<PathBuf> {
    let dir = args.out.clone().unwrap_or_else(|| {
        let stem = args
            .scenario
            .as_deref()
            .and_then(Path::file_stem)
            .map_or_else(|| name.to_string(), |s| s.to_string_lossy().into_owned());
        PathBuf::from("results").join(format!("{stem}-sweep"))
    });
    let named = format!("--out {}", dir.display());
    if dir.exists() && !dir.is_dir() {
        return Err(BadInput(format!("{named}: exists and is not a directory")).into());
    }
    let held = dir.join(CSV).exists() || dir.join(JSON).exists();
    if held && !args.resume && !args.force {
        return Err(BadInput(format!(
            "{named}: it holds a sweep; --resume to continue it, --force to replace it, or another --out"
        ))
        .into());
    }
    if args.force {
        for f in [CSV, JSON, SERIES] {
            let _ = std::fs::remove_file(dir.join(f));
        }
        let _ = std::fs::remove_dir_all(dir.join("runs"));
    }
    std::fs::create_dir_all(&dir)
        .map_err(|e| BadInput(format!("{named}: cannot create the directory: {e}")))?;
    Ok(dir)
}

/// With --resume, the rows DIR/sweep.csv already has, after checking that it is this sweep.
fn earlier_rows(
    args: &SweepArgs,
    dir: &Path,
    keys: &[String],
    definition: &Value,
) -> Result<Vec<RowRecord>> {
    if !args.resume || !dir.join(CSV).is_file() {
        return Ok(Vec::new());
    }
    let named = format!("--resume: {}", dir.display());
    let held: Value = std::fs::read_to_string(dir.join(JSON))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .ok_or_else(|| BadInput(format!("{named} has no readable {JSON}")))?;
    for field in ["keys", "seeds", "base_scenario"] {
        if held.get(field) != definition.get(field) {
            return Err(BadInput(format!(
                "{named} holds a different sweep (its {JSON} differs at {field}); give the same arguments, or --force to replace it"
            ))
            .into());
        }
    }
    let (head, rows, torn) = table::read(&dir.join(CSV), keys.len())?;
    if head != table::header(keys) {
        return Err(BadInput(format!("{named}: {CSV} has another header")).into());
    }
    if torn > 0 {
        tracing::warn!("{named}: {torn} unreadable lines of {CSV} skipped; their rows run again");
    }
    tracing::info!("{named}: {} rows done, skipped", rows.len());
    Ok(rows)
}

/// DIR/sweep.json of `rows`; returns it.
fn write_json(
    dir: &Path,
    definition: &Value,
    rows: &[RowRecord],
    status: &str,
    timing: Option<Value>,
) -> Result<Value> {
    let mut doc = definition.clone();
    let failures: Vec<Value> = rows
        .iter()
        .filter(|r| r.status != "completed")
        .map(|r| json!({ "row": r.row, "values": r.values, "seed": r.seed, "status": r.status, "reason": r.reason }))
        .collect();
    let completed = rows.iter().filter(|r| r.status == "completed").count();
    let extra = json!({
        "status": status,
        "finished": rows.len(),
        "completed": completed,
        "failed": failures.len(),
        "aggregates": table::aggregates(rows),
        "failures": failures,
        "timing": timing,
    });
    if let (Some(d), Value::Object(e)) = (doc.as_object_mut(), extra) {
        d.extend(e);
    }
    let text = serde_json::to_string_pretty(&doc).map_err(|e| anyhow!(e))? + "\n";
    write_atomic(&dir.join(JSON), text.as_bytes())?;
    Ok(doc)
}

fn report(args: &SweepArgs, doc: &Value, out: &Path, quiet: bool) -> Result<()> {
    if args.json {
        outln!(
            "{}",
            serde_json::to_string_pretty(doc).map_err(|e| anyhow!(e))?
        );
        return Ok(());
    }
    let n = |k: &str| doc[k].as_u64().unwrap_or(0);
    let agg = &doc["aggregates"];
    let stat = |k: &str, s: &str| {
        agg[k][s]
            .as_f64()
            .map_or_else(|| "–".to_string(), |v| format!("{v:.4e}"))
    };
    let rate = doc["timing"]["runs_per_s"].as_f64().unwrap_or(0.0);
    outln!(
        "{}: {} of {} runs finished ({} completed, {} failed), {rate:.1} runs/s; results in {}",
        doc["scenario"].as_str().unwrap_or(""),
        n("finished"),
        n("runs"),
        n("completed"),
        n("failed"),
        out.display()
    );
    if !quiet {
        for k in [
            "e_yhat_t_minus",
            "e_y_t_minus",
            "first_below_1e6",
            "e_yhat_max_after_t",
            "control_max",
        ] {
            outln!(
                "  {k:<20} min {:>11}  median {:>11}  max {:>11}",
                stat(k, "min"),
                stat(k, "median"),
                stat(k, "max")
            );
        }
    }
    Ok(())
}
