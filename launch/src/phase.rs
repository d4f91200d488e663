//! Progress of the slow step before a run: validating a large network (its dense N×N
//! spectra take O(N³), about 40 s for N = 2000 on a loaded machine). A log line when it starts
//! and one when it has succeeded, and on a terminal a line counting the seconds meanwhile.
//! Small networks take milliseconds and say nothing, and so does a network refused at once.

use ptbc_numerics::Scenario;
use ptbc_numerics::scenario::{MAX_AGENTS, ScenarioError, ScenarioFile};
use std::io::{IsTerminal, Write};
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// From this many agents on validation takes long enough to be shown.
pub const LARGE_N: usize = 1000;

/// [`ptbc_runtime::bootstrap::validate_scenario`], shown as a phase for a large network.
pub fn validate(file: ScenarioFile, origin: String) -> Result<Scenario, ScenarioError> {
    let n = file.network.agents;
    let validate = || ptbc_runtime::bootstrap::validate_scenario(file, origin);
    if !(LARGE_N..=MAX_AGENTS).contains(&n) || !tracing::enabled!(tracing::Level::INFO) {
        return validate();
    }
    let what = format!("validating {n} agents (spectra of dense {n}×{n} matrices)");
    tracing::info!("{what} …");
    let start = Instant::now();
    let validated = with_ticker(&what, validate);
    if validated.is_ok() {
        tracing::info!("{what}: done in {:.1} s", start.elapsed().as_secs_f64());
    }
    validated
}

/// Runs `f`, and on a terminal counts the seconds on one line meanwhile.
fn with_ticker<T>(what: &str, f: impl FnOnce() -> T) -> T {
    if !std::io::stderr().is_terminal() {
        return f();
    }
    let start = Instant::now();
    let (done, wait) = mpsc::channel::<()>();
    let what = what.to_owned();
    let ticker = std::thread::spawn(move || {
        while let Err(mpsc::RecvTimeoutError::Timeout) = wait.recv_timeout(Duration::from_secs(1)) {
            eprint!("\r  {what}: {:.0} s", start.elapsed().as_secs_f64());
            let _ = std::io::stderr().flush();
        }
        eprint!("\r\x1b[K");
    });
    let out = f();
    drop(done);
    let _ = ticker.join();
    out
}
