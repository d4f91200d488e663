//! What the result files say when the process writing them could not finish them: files cut
//! back to their last complete row, the summary's figures recomputed from the metrics rows on
//! disk, and whole-file writes that leave a file complete or absent (a temporary name, then a
//! rename).
//!
//! `ptbc run` uses this when its coordinator died or hung before writing summary.json; the
//! result writer itself when a write failed (a full disk), so the summary describes exactly the
//! rows that are on disk.

use super::RunEnd;
use super::{Accumulator, ResultsError, Summary, WindowEnds, io_err};
use crate::clock::Clock;
use crate::scenario::Scenario;
use std::fs::{File, OpenOptions};
use std::io::{BufRead, BufReader, Read, Seek, SeekFrom};
use std::path::Path;

/// Writes `bytes` to `path` under a temporary name in the same directory (`.NAME.tmp`) and
/// renames it: a reader, a kill or a full disk never leaves part of the file under `path`.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = path.with_file_name(format!(".{name}.tmp"));
    let written = std::fs::write(&tmp, bytes).and_then(|()| std::fs::rename(&tmp, path));
    if written.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    written
}

/// Cuts `path` back to the end of its last complete line (a file that ends mid-row, because
/// its writer was killed or the disk filled, ends at the row before). A missing file is left
/// missing.
pub fn trim_to_complete_rows(path: &Path) -> Result<(), ResultsError> {
    let mut file = match OpenOptions::new().read(true).write(true).open(path) {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(io_err(path)(e)),
    };
    let len = file.metadata().map_err(io_err(path))?.len();
    let keep = end_of_last_line(&mut file, len).map_err(io_err(path))?;
    if keep < len {
        file.set_len(keep).map_err(io_err(path))?;
    }
    Ok(())
}

/// Offset just after the last `\n` of the first `len` bytes of `file` (0 if there is none),
/// reading backwards from the end.
fn end_of_last_line(file: &mut File, len: u64) -> std::io::Result<u64> {
    let mut chunk = vec![0u8; 64 * 1024];
    let mut end = len;
    while end > 0 {
        let start = end.saturating_sub(chunk.len() as u64);
        let part = &mut chunk[..(end - start) as usize];
        file.seek(SeekFrom::Start(start))?;
        file.read_exact(part)?;
        if let Some(i) = part.iter().rposition(|&b| b == b'\n') {
            return Ok(start + i as u64 + 1);
        }
        end = start;
    }
    Ok(0)
}

/// The summary's running figures from `dir/metrics.csv` (cut back to its last row that is
/// complete and well-formed first).
/// `windows`: where the clock's window ends lie (its rows are not used).
pub(super) fn accumulate_metrics_file(
    dir: &Path,
    (t_minus_index, t_star_index): (usize, usize),
    windows: &WindowEnds,
) -> Result<Accumulator, ResultsError> {
    let path = dir.join("metrics.csv");
    trim_to_complete_rows(&path)?;
    let mut acc = Accumulator {
        windows: windows.restarted(),
        ..Accumulator::default()
    };
    let file = match File::open(&path) {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(acc),
        Err(e) => return Err(io_err(&path)(e)),
    };
    let mut reader = BufReader::new(file);
    let mut line = String::new();
    let mut offset = 0u64;
    let mut k = 0usize;
    loop {
        line.clear();
        let read = reader.read_line(&mut line).map_err(io_err(&path))?;
        if read == 0 {
            return Ok(acc);
        }
        let is_header = offset == 0 && line.trim_end() == super::METRICS_HEADER;
        if !is_header {
            let Some(row) = parse_metrics_line(&line) else {
                // Not a row of ours: the rows end before it.
                let file = OpenOptions::new()
                    .write(true)
                    .open(&path)
                    .map_err(io_err(&path))?;
                file.set_len(offset).map_err(io_err(&path))?;
                return Ok(acc);
            };
            acc.add(k, &row, t_minus_index, t_star_index);
            k += 1;
        }
        offset += read as u64;
    }
}

fn parse_metrics_line(line: &str) -> Option<super::MetricsRow> {
    let mut v = [0.0; 6];
    let mut fields = line.trim_end_matches('\n').split(',');
    for slot in &mut v {
        *slot = fields.next()?.parse().ok()?;
    }
    if fields.next().is_some() {
        return None;
    }
    Some(super::MetricsRow {
        t: v[0],
        e_yhat: v[1],
        e_y: v[2],
        observer_error: v[3],
        disturbance_error: v[4],
        control_max: v[5],
    })
}

/// The summary of a run whose writer could not write one (it died or hung): metrics.csv and
/// trajectory.csv are cut back to complete rows, and the summary is that of exactly the rows
/// in metrics.csv. `ptbc run` writes it with [`write_summary`](super::write_summary) when its
/// coordinator could not.
pub fn salvage_summary(
    dir: &Path,
    scenario: &Scenario,
    clock: &Clock,
    end: RunEnd,
) -> Result<Summary, ResultsError> {
    trim_to_complete_rows(&dir.join("trajectory.csv"))?;
    let acc = accumulate_metrics_file(
        dir,
        (clock.t_minus_index(), clock.t_star_index()),
        &WindowEnds::at(clock.window_ends()),
    )?;
    Ok(super::summary_of(&acc, scenario, clock, end))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn temp(name: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("ptbc-salvage-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    #[test]
    fn a_partial_last_row_is_cut_off() {
        let dir = temp("trim");
        let p = dir.join("a.csv");
        for (text, want) in [
            ("h\n1,2\n3,", "h\n1,2\n"),
            ("h\n1,2\n", "h\n1,2\n"),
            ("h", ""),
            ("", ""),
        ] {
            std::fs::write(&p, text).unwrap();
            trim_to_complete_rows(&p).unwrap();
            assert_eq!(std::fs::read_to_string(&p).unwrap(), want, "{text:?}");
        }
        // Longer than one backwards chunk.
        let long = format!("h\n{}", "x".repeat(200_000));
        std::fs::write(&p, &long).unwrap();
        trim_to_complete_rows(&p).unwrap();
        assert_eq!(std::fs::read_to_string(&p).unwrap(), "h\n");
        trim_to_complete_rows(&dir.join("missing.csv")).unwrap();
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn metrics_rows_end_at_the_first_malformed_line() {
        let dir = temp("metrics");
        let header = super::super::METRICS_HEADER;
        std::fs::write(
            dir.join("metrics.csv"),
            format!("{header}\n0,1,2,3,4,5\n0.5,1,1,3,4,6\n0.7,1,x,3,4,5\n0.8,1,2,3,4,5\n1.0,1,2"),
        )
        .unwrap();
        let acc = accumulate_metrics_file(&dir, (1, 1), &WindowEnds::default()).unwrap();
        assert_eq!(acc.points, 2);
        assert_eq!(acc.e_y0, Some(2.0));
        assert_eq!(acc.e_y_t_minus, Some(1.0));
        assert_eq!(acc.control_max, Some(6.0));
        assert_eq!(
            std::fs::read_to_string(dir.join("metrics.csv")).unwrap(),
            format!("{header}\n0,1,2,3,4,5\n0.5,1,1,3,4,6\n")
        );
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn an_atomic_write_leaves_no_temporary_file() {
        let dir = temp("atomic");
        let p = dir.join("s.json");
        write_atomic(&p, b"{}\n").unwrap();
        write_atomic(&p, b"{\"a\": 1}\n").unwrap();
        assert_eq!(std::fs::read_to_string(&p).unwrap(), "{\"a\": 1}\n");
        let names: Vec<_> = std::fs::read_dir(&dir)
            .unwrap()
            .flatten()
            .map(|e| e.file_name())
            .collect();
        assert_eq!(names, vec![std::ffi::OsString::from("s.json")]);
        assert!(write_atomic(&dir.join("no/such/dir.json"), b"x").is_err());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
