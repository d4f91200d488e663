//! CSV files written in whole rows. Rows are buffered and written out at row boundaries; when a
//! write fails (a full disk) the file is cut back to the end of the last row written completely,
//! so a results file never ends in part of a row, whatever the error.

use super::{ResultsError, io_err};
use std::fs::File;
use std::io::{Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

/// Bytes buffered before they go to the file (the capacity of a default `BufWriter`).
const CAPACITY: usize = 8 * 1024;

/// One CSV file of the results directory, open for appending rows.
pub(super) struct RowFile {
    path: PathBuf,
    file: File,
    buf: Vec<u8>,
    /// Length of the file up to the end of the last row known to be written completely.
    committed: u64,
    /// A write failed: the file is cut back and takes no more rows.
    failed: bool,
}

impl RowFile {
    pub(super) fn create(path: &Path) -> Result<Self, ResultsError> {
        Ok(Self {
            path: path.to_path_buf(),
            file: File::create(path).map_err(io_err(path))?,
            buf: Vec::with_capacity(CAPACITY),
            committed: 0,
            failed: false,
        })
    }

    /// Appends `rows` (whole lines, each ending in `\n`).
    pub(super) fn push(&mut self, rows: &[u8]) -> Result<(), ResultsError> {
        self.buf.extend_from_slice(rows);
        if self.buf.len() >= CAPACITY {
            self.write_out()?;
        }
        Ok(())
    }

    /// Puts every row pushed so far into the file.
    pub(super) fn write_out(&mut self) -> Result<(), ResultsError> {
        if self.buf.is_empty() || self.failed {
            return Ok(());
        }
        match self.file.write_all(&self.buf) {
            Ok(()) => {
                self.committed += self.buf.len() as u64;
                self.buf.clear();
                Ok(())
            }
            Err(e) => {
                self.failed = true;
                self.buf.clear();
                // Shrinking a file needs no space; what part of the buffer made it is cut off.
                let _ = self.file.set_len(self.committed);
                let _ = self.file.seek(SeekFrom::Start(self.committed));
                Err(io_err(&self.path)(e))
            }
        }
    }
}

impl Drop for RowFile {
    /// A file dropped after an error elsewhere still gets its complete rows.
    fn drop(&mut self) {
        let _ = self.write_out();
    }
}
