//! The one reader of `/proc/<pid>/stat` of every ptbc process (and of the tests): process
//! state, parent, start time and CPU time of another process, for liveness checks that must not
//! mistake a recycled pid for the process they watch.
//!
//! The command name (field 2) is in parentheses and may contain anything, spaces and `)`
//! included, and need not be UTF-8: every field after it is read from after the *last* `)`.

/// What `/proc/<pid>/stat` says about a process (proc(5) field numbers in brackets).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ProcStat {
    /// The command name, without its parentheses (lossily decoded).
    pub comm: String,
    /// Field 3: R running, S sleeping, D disk wait, T stopped, t traced, Z zombie, X dead, ...
    pub state: char,
    /// Field 4: the parent process id.
    pub ppid: i32,
    /// Field 14: user-mode CPU time, in clock ticks.
    pub utime: u64,
    /// Field 15: kernel-mode CPU time, in clock ticks.
    pub stime: u64,
    /// Field 22: start time after boot, in clock ticks: with the pid, it names one process.
    pub start_time: u64,
}

impl ProcStat {
    /// Parses the contents of a stat file; `None` if it is not one.
    pub fn parse(text: &[u8]) -> Option<Self> {
        let open = text.iter().position(|&b| b == b'(')?;
        let close = text.iter().rposition(|&b| b == b')')?;
        let comm = String::from_utf8_lossy(text.get(open + 1..close)?).into_owned();
        let rest = std::str::from_utf8(&text[close + 1..]).ok()?;
        // Fields from [3] on: index 0 is the state.
        let f: Vec<&str> = rest.split_ascii_whitespace().collect();
        let field = |i: usize| f.get(i).and_then(|v| v.parse::<u64>().ok());
        let mut state = f.first()?.chars();
        let s = state.next()?;
        if state.next().is_some() {
            return None;
        }
        Some(Self {
            comm,
            state: s,
            ppid: f.get(1)?.parse().ok()?,
            utime: field(11)?,
            stime: field(12)?,
            start_time: field(19)?,
        })
    }

    /// Exited (a zombie only waits to be reaped) or being torn down.
    pub fn has_ended(&self) -> bool {
        matches!(self.state, 'Z' | 'X')
    }

    /// Stopped by a signal (SIGSTOP, ...) or by a debugger: alive, but not running.
    pub fn is_stopped(&self) -> bool {
        matches!(self.state, 'T' | 't')
    }
}

/// The stat of process `pid`; `None` if there is no such process (or pid 0).
pub fn stat(pid: u32) -> Option<ProcStat> {
    if pid == 0 {
        return None;
    }
    ProcStat::parse(&std::fs::read(format!("/proc/{pid}/stat")).ok()?)
}

/// The state letter of process `pid` (see [`ProcStat::state`]).
pub fn state(pid: u32) -> Option<char> {
    stat(pid).map(|s| s.state)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line(comm: &str) -> Vec<u8> {
        format!(
            "4242 ({comm}) T 17 4242 4242 0 -1 4194560 100 0 0 0 7 3 0 0 20 0 1 0 987654 1000 10 \
             18446744073709551615 1 1 0 0 0 0 0 0 0 0 0 0 17 1 0 0 0 0 0\n"
        )
        .into_bytes()
    }

    #[test]
    fn plain_command_name() {
        let s = ProcStat::parse(&line("ptbc-agent")).unwrap();
        assert_eq!(
            s,
            ProcStat {
                comm: "ptbc-agent".into(),
                state: 'T',
                ppid: 17,
                utime: 7,
                stime: 3,
                start_time: 987654,
            }
        );
        assert!(s.is_stopped() && !s.has_ended());
    }

    #[test]
    fn command_name_with_spaces_and_parentheses() {
        for comm in ["a b", "x) S 1 2 (y", "))", "(", ") R 99 "] {
            let s = ProcStat::parse(&line(comm)).unwrap();
            assert_eq!(s.comm, comm);
            assert_eq!(
                (s.state, s.ppid, s.start_time),
                ('T', 17, 987654),
                "{comm:?}"
            );
        }
    }

    #[test]
    fn command_name_that_is_not_utf8() {
        let mut text = b"7 (a\xff\xfeb) S 1 ".to_vec();
        text.extend_from_slice(&line("x")[14..]);
        let s = ProcStat::parse(&text).unwrap();
        assert_eq!((s.state, s.ppid), ('S', 1));
    }

    #[test]
    fn not_a_stat_file() {
        for bad in [
            &b""[..],
            b"12 ptbc R 1",
            b"12 (ptbc)",
            b"12 (ptbc) R x 1",
            b"12 (p) RR 1",
        ] {
            assert_eq!(
                ProcStat::parse(bad),
                None,
                "{:?}",
                String::from_utf8_lossy(bad)
            );
        }
    }

    #[test]
    fn this_process() {
        // (The state is that of the main thread, which may be waiting for this test's.)
        let me = stat(std::process::id()).unwrap();
        assert!(!me.has_ended() && !me.is_stopped());
        assert_eq!(me.ppid, std::os::unix::process::parent_id() as i32);
        assert_eq!(stat(std::process::id()).unwrap().start_time, me.start_time);
        assert_eq!(stat(0), None);
    }
}
