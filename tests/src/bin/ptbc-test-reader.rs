//! `ptbc-test-reader RUN_ID NODE_NAME`: attaches a reader to the run's live `metrics` stream,
//! prints `attached` once it is, and then never reads, for at most 120 s. A process of its own,
//! so that `tests/tests/network.rs` can SIGKILL a reader that `--wait-for-readers` waits for
//! (the test process itself cannot be killed).

use anyhow::{Context, Result, bail};
use ptbc_runtime::ipc::{self, MetricsSubscriber, RunId, Topology};
use std::io::Write;
use std::time::Duration;

fn main() -> std::process::ExitCode {
    match run() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("ptbc-test-reader: {e:#}");
            std::process::ExitCode::from(2)
        }
    }
}

fn run() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [run, name] = args.as_slice() else {
        bail!("usage: ptbc-test-reader RUN_ID NODE_NAME");
    };
    let run: RunId = run.parse().context("RUN_ID")?;
    let node = ipc::create_node(run, name).context("reader node")?;
    // The metrics stream's limits do not depend on the network: any topology opens it.
    let topology = Topology::ring(2, 2).context("topology")?;
    let _reader = MetricsSubscriber::create(&node, &topology).context("metrics subscriber")?;
    println!("attached");
    std::io::stdout().flush().context("stdout")?;
    std::thread::sleep(Duration::from_secs(120));
    Ok(())
}
