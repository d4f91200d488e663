//! The line protocol to `ptbc run` on stdout (`ready <run-id>`, `progress <done> <total> <t>`,
//! `failed <reason>`, `done <status>`), written so that the run never depends on the launcher
//! reading it: a pipe on stdout is made non-blocking, and a line that does not fit (the
//! launcher is stopped, or too slow) is dropped, not waited for. Lines are far shorter than
//! `PIPE_BUF`, so a line is written whole or not at all.

use std::io::ErrorKind;
use std::os::fd::AsFd;
use std::sync::atomic::{AtomicU64, Ordering};

/// Lines dropped because the pipe was full.
static DROPPED: AtomicU64 = AtomicU64::new(0);

/// Makes stdout non-blocking if it is a pipe (under `ptbc run`); a terminal or a file is left
/// as it is, since the flag would be shared with whoever else writes to it.
pub fn make_stdout_non_blocking() {
    let out = std::io::stdout();
    let fd = out.as_fd();
    let is_pipe = rustix::fs::fstat(fd)
        .map(|st| rustix::fs::FileType::from_raw_mode(st.st_mode) == rustix::fs::FileType::Fifo)
        .unwrap_or(false);
    if !is_pipe {
        return;
    }
    if let Ok(flags) = rustix::fs::fcntl_getfl(fd) {
        let _ = rustix::fs::fcntl_setfl(fd, flags | rustix::fs::OFlags::NONBLOCK);
    }
}

/// Writes `line` and a newline to `fd` in one write; false if it was dropped.
pub fn write_line(fd: impl AsFd, line: &str) -> bool {
    let mut buf = Vec::with_capacity(line.len() + 1);
    buf.extend_from_slice(line.as_bytes());
    buf.push(b'\n');
    loop {
        match rustix::io::write(&fd, &buf) {
            Ok(n) if n == buf.len() => return true,
            // Only a line longer than PIPE_BUF can be cut; the rest of it is not sent.
            Ok(_) => return false,
            Err(e) if e == rustix::io::Errno::INTR => continue,
            Err(e) => {
                let e = std::io::Error::from(e);
                if e.kind() == ErrorKind::WouldBlock {
                    DROPPED.fetch_add(1, Ordering::Relaxed);
                }
                return false;
            }
        }
    }
}

/// One line of the protocol to `ptbc run`; dropped if the launcher is not reading.
pub(crate) fn say(line: &str) {
    let _ = write_line(std::io::stdout(), line);
}

/// How many lines were dropped so far.
pub fn dropped() -> u64 {
    DROPPED.load(Ordering::Relaxed)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::{Duration, Instant};

    #[test]
    fn a_full_pipe_drops_lines_instead_of_blocking() {
        let (reader, writer) = rustix::pipe::pipe().unwrap();
        let flags = rustix::fs::fcntl_getfl(&writer).unwrap();
        rustix::fs::fcntl_setfl(&writer, flags | rustix::fs::OFlags::NONBLOCK).unwrap();
        let line = "progress 100 14227 0.123456789";
        let start = Instant::now();
        let (mut sent, mut dropped) = (0usize, 0usize);
        // The pipe holds 64 KiB by default: far fewer lines than these.
        for _ in 0..10_000 {
            if write_line(&writer, line) {
                sent += 1;
            } else {
                dropped += 1;
            }
        }
        assert!(start.elapsed() < Duration::from_secs(5), "writing blocked");
        assert!(sent > 0 && dropped > 0, "sent {sent}, dropped {dropped}");
        // What was sent is whole lines only.
        let mut buf = vec![0u8; (line.len() + 1) * sent + 1];
        let n = rustix::io::read(&reader, &mut buf).unwrap();
        assert_eq!(n, (line.len() + 1) * sent);
        assert!(
            String::from_utf8_lossy(&buf[..n])
                .lines()
                .all(|l| l == line)
        );
    }
}
