//! The rows of a sweep: one line of DIR/sweep.csv per finished run (whole lines, full
//! precision, the swept values as given), read back for `--resume` and `ptbc plot`, and the
//! aggregates of DIR/sweep.json.

use anyhow::{Context, Result, anyhow};
use ptbc_numerics::results::{ConsensusMetrics, RunMetrics, push_f64};
use serde_json::{Value, json};
use std::path::Path;

/// The metric columns after the swept values and the seed, in file order; the last is the run's
/// own error estimate (summary.json `error_estimate.overall_relative`).
pub const METRICS: [&str; 9] = [
    "e_y0",
    "e_yhat_t_minus",
    "e_y_t_minus",
    "first_below_1e3",
    "first_below_1e6",
    "e_yhat_max_after_t",
    "e_y_max_after_t",
    "control_max",
    "estimated_relative_error",
];

/// One finished run.
#[derive(Debug, Clone, PartialEq)]
pub struct RowRecord {
    pub row: usize,
    /// The swept values as given, one per swept key.
    pub values: Vec<String>,
    pub seed: u64,
    /// t0 + T of the run.
    pub t_star: f64,
    pub status: String,
    pub metrics: RunMetrics,
    /// Summary.json `error_estimate.overall_relative` of the run.
    pub estimated_error: Option<f64>,
    pub steps: usize,
    pub wall_time_s: f64,
    pub reason: Option<String>,
}

impl RowRecord {
    /// The metric columns, in [`METRICS`] order.
    pub fn metric_values(&self) -> [Option<f64>; METRICS.len()] {
        let c = &self.metrics.consensus;
        [
            c.e_y0,
            c.e_yhat_t_minus,
            c.e_y_t_minus,
            c.first_below_1e3,
            c.first_below_1e6,
            c.e_yhat_max_after_t,
            c.e_y_max_after_t,
            self.metrics.control_max,
            self.estimated_error,
        ]
    }
}

/// The header line for the swept `keys`.
pub fn header(keys: &[String]) -> String {
    let mut cols = vec!["row".to_string()];
    cols.extend(keys.iter().map(|k| quote(k)));
    cols.push("seed".into());
    cols.push("t_star".into());
    cols.push("status".into());
    cols.extend(METRICS.iter().map(|s| s.to_string()));
    cols.extend(["steps", "wall_time_s", "reason"].map(String::from));
    cols.join(",")
}

/// A CSV field: quoted when it holds a comma, a quote or a line break.
fn quote(s: &str) -> String {
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

/// The line of a row, with its line break.
pub fn line(r: &RowRecord) -> String {
    let mut o = r.row.to_string();
    for v in &r.values {
        o.push(',');
        o.push_str(&quote(v));
    }
    o.push_str(&format!(",{},", r.seed));
    push_f64(&mut o, r.t_star);
    o.push_str(&format!(",{}", r.status));
    for v in r.metric_values() {
        o.push(',');
        if let Some(v) = v {
            push_f64(&mut o, v);
        }
    }
    o.push_str(&format!(",{},", r.steps));
    push_f64(&mut o, r.wall_time_s);
    o.push(',');
    if let Some(reason) = &r.reason {
        o.push_str(&quote(&reason.replace(['\n', '\r'], " ")));
    }
    o.push('\n');
    o
}

/// Splits a CSV line into fields (quotes as [`quote`] writes them).
fn fields(line: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut cur = String::new();
    let mut quoted = false;
    let mut chars = line.chars().peekable();
    while let Some(c) = chars.next() {
        match (quoted, c) {
            (true, '"') if chars.peek() == Some(&'"') => {
                cur.push('"');
                chars.next();
            }
            (true, '"') => quoted = false,
            (false, '"') => quoted = true,
            (false, ',') => out.push(std::mem::take(&mut cur)),
            _ => cur.push(c),
        }
    }
    out.push(cur);
    out
}

/// A line back into its row, for `n_keys` swept keys; `None` when it is not one (torn).
pub fn parse_line(text: &str, n_keys: usize) -> Option<RowRecord> {
    let f = fields(text);
    if f.len() != n_keys + 7 + METRICS.len() {
        return None;
    }
    let num = |s: &str| -> Option<Option<f64>> {
        if s.is_empty() {
            Some(None)
        } else {
            s.parse::<f64>().ok().map(Some)
        }
    };
    let at = n_keys + 4;
    let mut m = [None; METRICS.len()];
    for (i, slot) in m.iter_mut().enumerate() {
        *slot = num(&f[at + i])?;
    }
    let rest = at + METRICS.len();
    Some(RowRecord {
        row: f[0].parse().ok()?,
        values: f[1..=n_keys].to_vec(),
        seed: f[n_keys + 1].parse().ok()?,
        t_star: f[n_keys + 2].parse().ok()?,
        status: f[n_keys + 3].clone(),
        metrics: RunMetrics {
            points: 0,
            consensus: ConsensusMetrics {
                e_y0: m[0],
                e_yhat_t_minus: m[1],
                e_y_t_minus: m[2],
                first_below_1e3: m[3],
                first_below_1e6: m[4],
                e_yhat_max_after_t: m[5],
                e_y_max_after_t: m[6],
            },
            control_max: m[7],
        },
        estimated_error: m[8],
        steps: f[rest].parse().ok()?,
        wall_time_s: num(&f[rest + 1])??,
        reason: Some(f[rest + 2].clone()).filter(|r| !r.is_empty()),
    })
}

/// The rows of a sweep.csv, by row index, and its header; lines that do not parse (a torn
/// last line) are skipped and counted.
pub fn read(path: &Path, n_keys: usize) -> Result<(String, Vec<RowRecord>, usize)> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut lines = text.lines();
    let head = lines
        .next()
        .ok_or_else(|| anyhow!("{}: empty file", path.display()))?
        .to_string();
    let mut rows = Vec::new();
    let mut torn = 0;
    for l in lines {
        match parse_line(l, n_keys) {
            Some(r) => rows.push(r),
            None => torn += 1,
        }
    }
    rows.sort_by_key(|r| r.row);
    rows.dedup_by_key(|r| r.row);
    Ok((head, rows, torn))
}

/// min, median, max of each metric over the completed rows.
pub fn aggregates(rows: &[RowRecord]) -> Value {
    let done: Vec<&RowRecord> = rows.iter().filter(|r| r.status == "completed").collect();
    let mut out = serde_json::Map::new();
    let mut columns: Vec<(&str, Vec<f64>)> = METRICS
        .iter()
        .enumerate()
        .map(|(i, name)| {
            (
                *name,
                done.iter().filter_map(|r| r.metric_values()[i]).collect(),
            )
        })
        .collect();
    columns.push(("wall_time_s", done.iter().map(|r| r.wall_time_s).collect()));
    for (name, mut v) in columns {
        v.sort_by(f64::total_cmp);
        let stats = if v.is_empty() {
            json!({ "count": 0 })
        } else {
            let mid = v.len() / 2;
            let median = if v.len() % 2 == 1 {
                v[mid]
            } else {
                0.5 * (v[mid - 1] + v[mid])
            };
            json!({ "count": v.len(), "min": v[0], "median": median, "max": v[v.len() - 1] })
        };
        out.insert(name.to_string(), stats);
    }
    Value::Object(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lines_read_back_exactly() {
        let r = RowRecord {
            row: 7,
            values: vec!["[-20, 20]".into(), "rk4".into()],
            seed: 2025,
            t_star: 3.0,
            status: "failed".into(),
            metrics: RunMetrics {
                consensus: ConsensusMetrics {
                    e_y0: Some(151.86230813746013),
                    e_yhat_t_minus: Some(1.9760193481488386e-11),
                    first_below_1e6: None,
                    ..Default::default()
                },
                ..Default::default()
            },
            estimated_error: Some(7.7e-9),
            steps: 9678,
            wall_time_s: 0.1,
            reason: Some("step 5: \"NaN\", stop".into()),
        };
        let l = line(&r);
        assert!(l.ends_with('\n'));
        assert_eq!(parse_line(l.trim_end(), 2), Some(r));
        assert_eq!(parse_line("7,1,2", 2), None);
    }
}
