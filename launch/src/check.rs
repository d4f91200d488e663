//! `ptbc check`: the spectra and Theorem 1's sufficient conditions of a scenario (warns, never
//! refuses).

use crate::args::{ScenarioArgs, load_scenario};
use crate::error::{BadInput, CliResult};
use crate::report;
use crate::stdout::{out, outln};
use clap::Args;
use ptbc_numerics::Clock;
use std::process::ExitCode;

#[derive(Debug, Args)]
pub struct CheckArgs {
    #[command(flatten)]
    pub scenario: ScenarioArgs,
    /// Print the table as JSON.
    #[arg(long)]
    pub json: bool,
}

pub fn check(args: CheckArgs) -> CliResult {
    let scenario = load_scenario(&args.scenario)?;
    let clock = Clock::new(&scenario).map_err(|e| BadInput(e.to_string()))?;
    if args.json {
        outln!("{}", report::check_json(&scenario, &clock));
    } else {
        out!("{}", report::check_text(&scenario, &clock));
    }
    Ok(ExitCode::SUCCESS)
}
