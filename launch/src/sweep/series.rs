//! E(t) of every run of a one-key sweep, kept only for the overlay figure: thinned while the
//! run goes to the first, smallest, largest and last point of each of [`COLUMNS`] time
//! columns (the dip to 1e-11 at T− stays), so memory is bounded whatever the grid, and saved
//! as DIR/sweep_series.csv for `ptbc plot DIR`.

use anyhow::{Context, Result};
use ptbc_numerics::MetricsRow;
use ptbc_numerics::results::push_f64;
use std::path::Path;

/// Time columns of the thinning (the figure is 1200 px wide).
const COLUMNS: usize = 800;

/// The thinned E_yhat(t) of one run.
#[derive(Debug, Clone, Default)]
pub struct Series {
    pub row: usize,
    pub t: Vec<f64>,
    pub e_yhat: Vec<f64>,
}

/// Streams a run's rows into its [`Series`].
pub struct Decimator {
    t0: f64,
    span: f64,
    column: Option<usize>,
    /// first, min, max, last of the current column, as (t, E).
    bucket: Vec<(f64, f64)>,
    out: Series,
    /// The try of the tolerance's rule whose rows these are.
    try_no: u32,
}

impl Decimator {
    pub fn new(t0: f64, t_end: f64) -> Self {
        Self {
            t0,
            span: (t_end - t0).max(f64::MIN_POSITIVE),
            column: None,
            bucket: Vec::with_capacity(4),
            out: Series::default(),
            try_no: 1,
        }
    }

    /// Forgets the rows of an earlier try when `try_no` is a later one: the run's series is its
    /// last try's (`ptbc_numerics::sweep::run_one_chosen`).
    pub fn restart_for(&mut self, try_no: u32) {
        if try_no != self.try_no {
            self.try_no = try_no;
            self.column = None;
            self.bucket.clear();
            self.out = Series::default();
        }
    }

    pub fn push(&mut self, row: &MetricsRow) {
        let col = (((row.t - self.t0) / self.span) * COLUMNS as f64).max(0.0) as usize;
        if self.column != Some(col) {
            self.flush();
            self.column = Some(col);
        }
        let p = (row.t, row.e_yhat);
        if self.bucket.is_empty() {
            self.bucket.extend([p; 4]);
            return;
        }
        if p.1 < self.bucket[1].1 {
            self.bucket[1] = p;
        }
        if p.1 > self.bucket[2].1 {
            self.bucket[2] = p;
        }
        self.bucket[3] = p;
    }

    fn flush(&mut self) {
        let mut pts = std::mem::take(&mut self.bucket);
        pts.sort_by(|a, b| a.0.total_cmp(&b.0));
        pts.dedup_by(|a, b| a.0 == b.0);
        for (t, e) in pts {
            self.out.t.push(t);
            self.out.e_yhat.push(e);
        }
    }

    pub fn finish(mut self, row: usize) -> Series {
        self.flush();
        self.out.row = row;
        self.out
    }
}

/// Writes every series into `path` (`row,t,E_yhat`).
pub fn write(path: &Path, series: &[Series]) -> Result<()> {
    let mut o = String::from("row,t,E_yhat\n");
    for s in series {
        for (t, e) in s.t.iter().zip(&s.e_yhat) {
            o.push_str(&s.row.to_string());
            o.push(',');
            push_f64(&mut o, *t);
            o.push(',');
            push_f64(&mut o, *e);
            o.push('\n');
        }
    }
    crate::sweep::write_atomic(path, o.as_bytes())
}

/// The series of `path`, by row; a missing file is none.
pub fn read(path: &Path) -> Result<Vec<Series>> {
    if !path.is_file() {
        return Ok(Vec::new());
    }
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut out: Vec<Series> = Vec::new();
    for l in text.lines().skip(1) {
        let mut f = l.split(',');
        let (Some(r), Some(t), Some(e)) = (f.next(), f.next(), f.next()) else {
            continue;
        };
        let (Ok(r), Ok(t), Ok(e)) = (r.parse::<usize>(), t.parse::<f64>(), e.parse::<f64>()) else {
            continue;
        };
        if out.last().is_none_or(|s| s.row != r) {
            out.push(Series {
                row: r,
                ..Default::default()
            });
        }
        if let Some(s) = out.last_mut() {
            s.t.push(t);
            s.e_yhat.push(e);
        }
    }
    out.sort_by_key(|s| s.row);
    Ok(out)
}
