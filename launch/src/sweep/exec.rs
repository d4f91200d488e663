//! Running the rows of a sweep in parallel, in process: `jobs` threads take the next row in
//! combination order, and this thread writes each finished row to sweep.csv as soon as every
//! row before it (in the order of the rows to run) is written, so the file grows in
//! combination order whatever the number of threads. A signal stops the threads at their
//! next step boundary: the rows they were in are dropped (a `--resume` runs them), the
//! finished ones are kept.

use super::plan::Run;
use super::series::{Decimator, Series};
use super::table::{RowRecord, line};
use anyhow::{Context, Result};
use ptbc_numerics::sweep::run_one_chosen;
use ptbc_runtime::signals;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// What the threads are given.
pub struct Work<'a> {
    pub runs: &'a [Run],
    /// Rows to run, ascending.
    pub todo: Vec<usize>,
    /// Swept keys (the first settings of every run; a seed follows).
    pub n_keys: usize,
    pub jobs: usize,
    /// DIR/runs when --keep-runs.
    pub keep: Option<PathBuf>,
    /// Keep a decimated E(t) of every run (for the overlay figure), over [t0, t_end].
    pub series: Option<(f64, f64)>,
    pub quiet: bool,
}

/// What came of it.
pub struct Done {
    pub rows: Vec<RowRecord>,
    pub series: Vec<Series>,
    /// Rows stopped by the signal (not written).
    pub interrupted: usize,
    pub elapsed: Duration,
}

struct Finished {
    record: Option<RowRecord>,
    series: Option<Series>,
}

/// Runs `work.todo`, appending each finished row to `csv`.
pub fn execute(work: &Work<'_>, csv: &mut File, csv_path: &Path) -> Result<Done> {
    let start = Instant::now();
    let next = AtomicUsize::new(0);
    let (tx, rx) = mpsc::channel::<(usize, Finished)>();
    let mut done = Done {
        rows: Vec::new(),
        series: Vec::new(),
        interrupted: 0,
        elapsed: Duration::ZERO,
    };
    let mut progress = Progress::new(work.todo.len(), work.quiet);
    std::thread::scope(|scope| -> Result<()> {
        for _ in 0..work.jobs.clamp(1, work.todo.len().max(1)) {
            let tx = tx.clone();
            let next = &next;
            scope.spawn(move || worker(work, next, &tx));
        }
        drop(tx);
        // Finished rows waiting for an earlier one, by position in `todo`.
        let mut pending: BTreeMap<usize, RowRecord> = BTreeMap::new();
        let mut written = 0;
        for (pos, f) in rx {
            match f.record {
                Some(r) => {
                    pending.insert(pos, r);
                }
                None => done.interrupted += 1,
            }
            done.series.extend(f.series);
            while let Some(r) = pending.remove(&written) {
                write_row(csv, csv_path, &r)?;
                done.rows.push(r);
                written += 1;
            }
            progress.update(done.rows.len() + pending.len() + done.interrupted);
        }
        // Stopped by a signal: the rows finished after the first unfinished one.
        for (_, r) in pending {
            write_row(csv, csv_path, &r)?;
            done.rows.push(r);
        }
        Ok(())
    })?;
    progress.finish();
    done.elapsed = start.elapsed();
    Ok(done)
}

fn write_row(csv: &mut File, path: &Path, r: &RowRecord) -> Result<()> {
    // One write per line: a killed sweep leaves whole lines.
    csv.write_all(line(r).as_bytes())
        .with_context(|| format!("writing {}", path.display()))
}

fn worker(work: &Work<'_>, next: &AtomicUsize, tx: &mpsc::Sender<(usize, Finished)>) {
    loop {
        if signals::received().is_some() {
            return;
        }
        let pos = next.fetch_add(1, Ordering::SeqCst);
        let Some(&row) = work.todo.get(pos) else {
            return;
        };
        let f = run_row(work, row);
        if tx.send((pos, f)).is_err() {
            return;
        }
    }
}

fn run_row(work: &Work<'_>, row: usize) -> Finished {
    let run = &work.runs[row];
    let keep = work.keep.as_ref().map(|d| d.join(row.to_string()));
    let mut dec = work.series.map(|(t0, t1)| Decimator::new(t0, t1));
    let started = Instant::now();
    let result = run_one_chosen(
        &run.scenario,
        &run.clock,
        keep.as_deref(),
        || signals::received().is_some(),
        |try_no, m| {
            if let Some(d) = &mut dec {
                d.restart_for(try_no);
                d.push(m);
            }
        },
    );
    let values = run
        .settings
        .iter()
        .take(work.n_keys)
        .map(|s| s.text.clone())
        .collect();
    let seed = run.scenario.resolved.initial.seed;
    let t_star = run.scenario.protocol.t_star();
    let record = match result {
        Ok(o) if o.status == ptbc_numerics::Status::Interrupted => None,
        Ok(o) => Some(RowRecord {
            row,
            values,
            seed,
            t_star,
            status: crate::report::status_str(o.status).to_string(),
            metrics: o.metrics,
            estimated_error: o.error_estimate.and_then(|e| e.overall_relative),
            steps: o.steps,
            wall_time_s: o.wall_time_s,
            reason: o.reason,
        }),
        Err(e) => Some(RowRecord {
            row,
            values,
            seed,
            t_star,
            status: "failed".into(),
            metrics: Default::default(),
            estimated_error: None,
            steps: run.clock.steps(),
            wall_time_s: started.elapsed().as_secs_f64(),
            reason: Some(e.to_string()),
        }),
    };
    let series = match (&record, dec) {
        (Some(_), Some(d)) => Some(d.finish(row)),
        _ => None,
    };
    Finished { record, series }
}

/// Runs done, runs/s and the time to go: a bar on a terminal, a log line every 5 s otherwise.
struct Progress {
    total: usize,
    tty: bool,
    quiet: bool,
    start: Instant,
    last: Option<Instant>,
}

impl Progress {
    fn new(total: usize, quiet: bool) -> Self {
        Self {
            total,
            tty: std::io::stderr().is_terminal() && !quiet,
            quiet,
            start: Instant::now(),
            last: None,
        }
    }

    fn update(&mut self, done: usize) {
        let now = Instant::now();
        let every = if self.tty {
            Duration::from_millis(100)
        } else {
            Duration::from_secs(5)
        };
        let due = self.last.is_none_or(|l| now.duration_since(l) >= every);
        if self.quiet || !(due || done == self.total) {
            return;
        }
        self.last = Some(now);
        let secs = now.duration_since(self.start).as_secs_f64().max(1e-9);
        let rate = done as f64 / secs;
        let eta = if rate > 0.0 {
            format!("{:.0} s", (self.total - done.min(self.total)) as f64 / rate)
        } else {
            "?".into()
        };
        if self.tty {
            let width = 30;
            let filled = width * done / self.total.max(1);
            eprint!(
                "\r  [{}{}] {done}/{} runs  {rate:.1} runs/s  ETA {eta}   ",
                "#".repeat(filled),
                " ".repeat(width - filled),
                self.total
            );
            let _ = std::io::stderr().flush();
        } else {
            tracing::info!("{done}/{} runs, {rate:.1} runs/s, ETA {eta}", self.total);
        }
    }

    fn finish(&mut self) {
        if self.tty && self.last.is_some() {
            eprintln!();
        }
    }
}
