//! Progress of the slow step before a run: validating a large network (its dense N×N
//! spectra take O(N³), about 40 s for N = 2000 on a loaded machine). A log line when it starts
//! and one when it ends, and on a terminal a line counting the seconds meanwhile. Small
//! networks take milliseconds and say nothing.

use ptbc_numerics::Scenario;
use ptbc_numerics::scenario::{ScenarioError, ScenarioFile};
use std::io::{IsTerminal, Write};
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// From this many agents on validation takes long enough to be shown.
pub const LARGE_N: usize = 1000;

/// [`ptbc_runtime::bootstrap::validate_scenario`], shown as a phase for a large network.
pub fn validate(file: ScenarioFile, origin: String) -> Result<Scenario, ScenarioError> {
    let n = file.network.agents;
    timed(
        &format!("validating {n} agents (spectra of dense {n}×{n} matrices)"),
        n >= LARGE_N,
        || ptbc_runtime::bootstrap::validate_scenario(file, origin),
    )
}

/// Runs `f`; when it is `slow`, says so at the start and the end, and counts seconds on a
/// terminal meanwhile.
pub fn timed<T>(what: &str, slow: bool, f: impl FnOnce() -> T) -> T {
    if !slow || !tracing::enabled!(tracing::Level::INFO) {
        return f();
    }
    tracing::info!("{what} …");
    let start = Instant::now();
    let (done, wait) = mpsc::channel::<()>();
    let ticker = std::io::stderr().is_terminal().then(|| {
        let what = what.to_owned();
        std::thread::spawn(move || {
            while let Err(mpsc::RecvTimeoutError::Timeout) =
                wait.recv_timeout(Duration::from_secs(1))
            {
                eprint!("\r  {what}: {:.0} s", start.elapsed().as_secs_f64());
                let _ = std::io::stderr().flush();
            }
            eprint!("\r\x1b[K");
        })
    });
    let out = f();
    drop(done);
    if let Some(t) = ticker {
        let _ = t.join();
    }
    tracing::info!("{what}: done in {:.1} s", start.elapsed().as_secs_f64());
    out
}
