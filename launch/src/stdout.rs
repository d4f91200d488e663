//! Stdout of every subcommand. A reader that goes away early (`ptbc example | head -3`) ends
//! the output quietly: nothing more is written, no panic, and the command carries on to its
//! normal end (a run still finishes, writes its files and cleans up) and exit code, so a
//! successful command exits 0 — the pipeline's reader chose to stop reading, the command did
//! not fail. Any other write error ends the output the same way, with one warning.

use std::io::{ErrorKind, Write};
use std::sync::atomic::{AtomicBool, Ordering};

/// Set once stdout failed: from then on nothing is written.
static GONE: AtomicBool = AtomicBool::new(false);

/// Writes `args` (and flushes, so a closed pipe shows now and not at exit, where the standard
/// library would report it on stderr).
pub fn write(args: std::fmt::Arguments<'_>) {
    if GONE.load(Ordering::Relaxed) {
        return;
    }
    let mut out = std::io::stdout().lock();
    if let Err(e) = out.write_fmt(args).and_then(|()| out.flush()) {
        GONE.store(true, Ordering::Relaxed);
        if e.kind() != ErrorKind::BrokenPipe {
            tracing::warn!("writing to stdout failed: {e}; the rest of the output is dropped");
        }
    }
}

/// `print!` through [`write()`].
macro_rules! out {
    ($($t:tt)*) => {
        $crate::stdout::write(format_args!($($t)*))
    };
}

/// `println!` through [`write()`].
macro_rules! outln {
    ($($t:tt)*) => {
        $crate::stdout::write(format_args!("{}\n", format_args!($($t)*)))
    };
}

pub(crate) use {out, outln};
