//! `ptbc simulate`: every agent in this process, the reference the distributed run must equal
//! bit for bit.

use crate::args::{Results, RunArgs, load_scenario, prepare_out_dir};
use crate::error::{BadInput, CliResult, EXIT_FAILED};
use crate::report;
use crate::stdout::{out, outln};
use anyhow::{Context, anyhow};
use ptbc_numerics::step_control::{self, Estimated as _};
use ptbc_numerics::{Clock, PointSink, Scenario, Status, Summary};
use ptbc_runtime::signals;
use std::io::IsTerminal;
use std::path::Path;
use std::process::ExitCode;

pub fn simulate(args: RunArgs, quiet: bool) -> CliResult {
    let scenario = load_scenario(&args.scenario)?;
    let clock = Clock::new(&scenario).map_err(|e| BadInput(e.to_string()))?;
    let out = prepare_out_dir(&args, Results::Run(&scenario))?;
    tracing::info!(
        scenario = %scenario.name,
        agents = scenario.n_agents(),
        steps = clock.steps(),
        out = %out.display(),
        "simulating in one process"
    );
    signals::install();
    let tty = std::io::stderr().is_terminal() && !quiet && !args.json;
    let result = run_in_process(&scenario, &clock, &out, tty, &args);
    let summary = result.with_context(|| format!("simulation of {}", scenario.name))?;
    if args.json {
        outln!(
            "{}",
            serde_json::to_string_pretty(&summary).map_err(|e| anyhow!(e))?
        );
    } else {
        out!("{}", report::summary_text(&summary, &out, quiet));
    }
    Ok(match summary.status {
        Status::Completed => ExitCode::SUCCESS,
        Status::Interrupted => ExitCode::from(signals::exit_code()),
        Status::Failed => {
            eprintln!(
                "error: {}",
                summary.reason.as_deref().unwrap_or("the simulation failed")
            );
            ExitCode::from(EXIT_FAILED)
        }
    })
}

/// Simulates `scenario` into `dir` (a progress bar on a terminal, stopping at SIGINT/SIGTERM,
/// DIR/run.mcap with `--mcap`), then draws its figures unless `--no-plots`, whatever the
/// outcome: they show what was written. Without a given `solver.step_scale` each try of the
/// tolerance's rule (`ptbc_numerics::step_control::choose`) is a whole simulation into `dir`,
/// so a scenario whose first scale meets the tolerance costs no extra pass; the last try's
/// files stay.
pub fn run_in_process(
    scenario: &Scenario,
    clock: &Clock,
    dir: &Path,
    tty: bool,
    args: &RunArgs,
) -> anyhow::Result<Summary> {
    // Each try's summary states the search's verdict on it (why it stops above the tolerance
    // after that try, if it does), so summary.json and run.mcap's copy are right as written.
    let chosen = step_control::choose(scenario, clock.clone(), |s, clock, verdict| {
        let summary = simulate_once((s, clock, verdict), dir, tty, args)?;
        if let Some(e) = summary
            .estimate()
            .and_then(|e| e.overall_relative)
            .filter(|&e| e > s.solver.tolerance)
        {
            tracing::info!(
                step_scale = s.solver.step_scale,
                post_t_step_scale = s.solver.post_t_step_scale,
                estimate = e,
                tolerance = s.solver.tolerance,
                "the estimated error exceeds the tolerance"
            );
        }
        Ok::<_, anyhow::Error>(summary)
    });
    let chosen = chosen.map(|c| c.outcome);
    if !args.no_plots {
        let failed = !matches!(&chosen, Ok(s) if s.status == Status::Completed);
        crate::plot::after_run(dir, failed);
    }
    chosen
}

/// One simulation of `scenario` on `clock` into `dir`, a try of the tolerance's search with
/// its `verdict`.
fn simulate_once(
    (scenario, clock, verdict): (&Scenario, &Clock, Option<step_control::Verdict>),
    dir: &Path,
    tty: bool,
    args: &RunArgs,
) -> anyhow::Result<Summary> {
    let mut sinks: Vec<Box<dyn PointSink>> = Vec::new();
    if args.mcap {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let recorder = ptbc_record::McapRecorder::create(dir, scenario)
            .context("creating the MCAP recording")?;
        sinks.push(Box::new(recorder));
    }
    let mut bar = report::Progress::new(tty, clock.len());
    let result = ptbc_numerics::simulate::simulate_recorded(
        scenario,
        clock,
        dir,
        |p| bar.update(p.point, p.t),
        || signals::received().is_some(),
        (sinks, verdict),
    );
    bar.finish();
    Ok(result?)
}
