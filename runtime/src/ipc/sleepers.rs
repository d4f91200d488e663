//! The sleep board: one flag per waiter (agents 0..N−1, the coordinator at N) in a small shared
//! memory segment `/dev/shm/<prefix>sleepers`, so a publisher wakes a reader only when that
//! reader is about to block — a reader that is still polling sees the data without a system
//! call on either side.
//!
//! The flag is also what a blocking waiter sleeps on: a futex on the shared word
//! ([`sleep_on`], [`wake_sleeper`]), which costs one system call on each side; an iceoryx2
//! event (a datagram on a unix socket) cost several and a wake-up of the socket's waiter
//! besides. The waiter's iceoryx2 listener remains for notifiers without the board (outside
//! tools) and for iceoryx2's own events, taken after every sleep slice that timed out.
//!
//! Race-freedom is Dekker's: the waiter stores its flag, fences, and checks for data once more
//! before it blocks; the notifier publishes its data, fences, and reads the flag. With both
//! fences sequentially consistent at least one side sees the other's write, so either the waiter
//! finds the data or the notifier sees the flag and clears it; the futex wait sleeps only while
//! the flag is still set, so a wake-up that lands before the waiter sleeps is not lost.
//!
//! Each slot also holds its owner's publication counters ([`Counter`], used through
//! [`Doorbell`]): how many samples it has sent on its x̂ and telemetry streams (the
//! coordinator's slot: clock entries). A polling reader compares the counter with the samples
//! it has taken and calls iceoryx2's `receive` only when something is there; an empty
//! `receive` costs far more than one shared load, and a waiter polls many times per round.
//! The data itself still travels on the iceoryx2 streams; a reader without a doorbell (an
//! outside tool) just receives.
//!
//! Each slot also holds its owner's wait counts ([`WaitTally`]), written once per grid point, so
//! the coordinator can say in the summary whether the lock-step polled or blocked.
//!
//! Slot layout (64 bytes, one cache line, written only by the slot's owner):
//! offset 0 `u32` sleep flag, offset 8 `u64` [`Counter::Stream`], offset 16 `u64`
//! [`Counter::Telemetry`], offsets 24–48 `u64` the [`WaitTally`] fields in declaration order;
//! the coordinator's slot: offset 56 `u64` the run's wait regime ([`super::RegimeCell`]).

use rustix::fs::{self, Mode};
use rustix::io::Errno;
use rustix::{mm, shm};
use std::sync::Arc;
use std::sync::atomic::{AtomicU32, AtomicU64, Ordering, fence};

use super::run::RunId;
use ptbc_numerics::results::WaitTally;

/// Flags are a cache line apart so waiters do not slow each other down.
const SLOT_BYTES: usize = 64;

#[derive(Debug, thiserror::Error)]
pub enum SleepBoardError {
    #[error("sleep board {name}: {what} failed: {source}")]
    Os {
        name: String,
        what: &'static str,
        #[source]
        source: std::io::Error,
    },
    #[error("sleep board {name}: holds {got} bytes, expected {want} (another run's file?)")]
    Size { name: String, got: u64, want: u64 },
}

/// A mapped sleep board.
#[derive(Debug)]
pub struct SleepBoard {
    name: String,
    base: *mut u8,
    slots: usize,
    owner: bool,
}

// SAFETY: the mapping is only accessed through atomics.
unsafe impl Send for SleepBoard {}
// SAFETY: as for Send: every access to the mapping is an atomic operation.
unsafe impl Sync for SleepBoard {}

impl SleepBoard {
    fn shm_name(run: RunId) -> String {
        format!("/{}sleepers", run.prefix())
    }

    /// Creates the board of a run (the coordinator): `slots` = N + 1.
    pub fn create(run: RunId, slots: usize) -> Result<Self, SleepBoardError> {
        Self::map(run, slots, true)
    }

    /// Opens the board the coordinator created (an agent).
    pub fn open(run: RunId, slots: usize) -> Result<Self, SleepBoardError> {
        Self::map(run, slots, false)
    }

    fn map(run: RunId, slots: usize, create: bool) -> Result<Self, SleepBoardError> {
        let name = Self::shm_name(run);
        let os = |what: &'static str| {
            let name = name.clone();
            move |e: Errno| SleepBoardError::Os {
                name,
                what,
                source: e.into(),
            }
        };
        // A board this call created and could not finish is removed again.
        let undo = |e: SleepBoardError| {
            if create {
                let _ = shm::unlink(name.as_str());
            }
            e
        };
        let len = slots * SLOT_BYTES;
        let flags = if create {
            shm::OFlags::RDWR | shm::OFlags::CREATE | shm::OFlags::EXCL
        } else {
            shm::OFlags::RDWR
        };
        let fd =
            shm::open(name.as_str(), flags, Mode::RUSR | Mode::WUSR).map_err(os("shm_open"))?;
        if create {
            fs::ftruncate(&fd, len as u64)
                .map_err(os("ftruncate"))
                .map_err(undo)?;
        } else {
            let size = fs::fstat(&fd).map_err(os("fstat"))?.st_size as u64;
            if size != len as u64 {
                return Err(SleepBoardError::Size {
                    name: name.clone(),
                    got: size,
                    want: len as u64,
                });
            }
        }
        // SAFETY: a new shared mapping of `len` bytes of the segment (which holds exactly
        // that many) at an address the kernel picks; nothing else refers to that range.
        let base = unsafe {
            mm::mmap(
                std::ptr::null_mut(),
                len,
                mm::ProtFlags::READ | mm::ProtFlags::WRITE,
                mm::MapFlags::SHARED,
                &fd,
                0,
            )
        }
        .map_err(os("mmap"))
        .map_err(undo)?;
        // The mapping stays valid after the descriptor is closed (dropped here).
        drop(fd);
        Ok(Self {
            name,
            base: base.cast(),
            slots,
            owner: create,
        })
    }

    pub fn slots(&self) -> usize {
        self.slots
    }

    /// The flag of waiter `i` (agent index, or N for the coordinator).
    pub fn flag(&self, i: usize) -> Option<&AtomicU32> {
        (i < self.slots).then(|| {
            // SAFETY: in bounds of the mapping, aligned to 64 bytes, shared only via atomics.
            unsafe { &*self.base.add(i * SLOT_BYTES).cast::<AtomicU32>() }
        })
    }
}

/// A publication counter in a board slot.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Counter {
    /// Agent slots: x̂ samples sent; the coordinator's slot: clock entries sent.
    Stream = 1,
    /// Agent slots: telemetry samples sent.
    Telemetry = 2,
    /// The slot owner's [`WaitTally`], field by field.
    PolledHits = 3,
    PolledThenBlocked = 4,
    BlockedUnpolled = 5,
    LongYields = 6,
    /// The coordinator's slot: the run's wait regime ([`super::RegimeCell`]).
    Regime = 7,
}

impl SleepBoard {
    /// Counter `which` of slot `i`.
    pub fn counter(&self, i: usize, which: Counter) -> Option<&AtomicU64> {
        // SAFETY: `i` is checked against the board's size.
        (i < self.slots).then(|| unsafe { self.counter_unchecked(i, which) })
    }

    /// # Safety
    /// `i < self.slots`.
    unsafe fn counter_unchecked(&self, i: usize, which: Counter) -> &AtomicU64 {
        // SAFETY: offsets 8 and 16 are inside the 64-byte slot of an in-range `i` and 8-byte
        // aligned; the memory is shared only via atomics.
        unsafe {
            &*self
                .base
                .add(i * SLOT_BYTES + 8 * which as usize)
                .cast::<AtomicU64>()
        }
    }
}

impl SleepBoard {
    /// Slot `i`'s owner: its wait counts so far. Relaxed: the counts are statistics, read at
    /// the end of the run.
    pub fn publish_tally(&self, i: usize, tally: &WaitTally) {
        let fields = [
            (Counter::PolledHits, tally.polled_hits),
            (Counter::PolledThenBlocked, tally.polled_then_blocked),
            (Counter::BlockedUnpolled, tally.blocked_unpolled),
            (Counter::LongYields, tally.long_yields),
        ];
        for (which, v) in fields {
            if let Some(c) = self.counter(i, which) {
                c.store(v, Ordering::Relaxed);
            }
        }
    }

    /// The wait counts slot `i`'s owner published last (zero before it published any).
    pub fn tally(&self, i: usize) -> WaitTally {
        let get = |which| {
            self.counter(i, which)
                .map_or(0, |c| c.load(Ordering::Relaxed))
        };
        WaitTally {
            polled_hits: get(Counter::PolledHits),
            polled_then_blocked: get(Counter::PolledThenBlocked),
            blocked_unpolled: get(Counter::BlockedUnpolled),
            long_yields: get(Counter::LongYields),
        }
    }
}

/// One stream's publication counter, as held by its publisher and by each of its readers.
#[derive(Clone)]
pub struct Doorbell {
    board: Arc<SleepBoard>,
    slot: usize,
    which: Counter,
}

impl std::fmt::Debug for Doorbell {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "Doorbell({}, slot {}, {:?})",
            self.board.name, self.slot, self.which
        )
    }
}

impl Doorbell {
    /// `None` if `slot` is not on the board.
    pub fn new(board: Arc<SleepBoard>, slot: usize, which: Counter) -> Option<Self> {
        board.counter(slot, which)?;
        Some(Self { board, slot, which })
    }

    fn cell(&self) -> &AtomicU64 {
        // SAFETY: the slot was checked in `new`, and a board's size never changes.
        unsafe { self.board.counter_unchecked(self.slot, self.which) }
    }

    /// Publisher, after each send: `sent` samples are out. Release: a reader that sees the
    /// count also sees the sample in the iceoryx2 queue.
    #[inline]
    pub fn ring(&self, sent: u64) {
        self.cell().store(sent, Ordering::Release);
    }

    /// Reader: has sample number `next` (0-based) been sent?
    #[inline]
    pub fn rung(&self, next: u64) -> bool {
        self.cell().load(Ordering::Acquire) > next
    }
}

impl Drop for SleepBoard {
    fn drop(&mut self) {
        // SAFETY: unmapping our own mapping, which nothing uses any more (atomics borrowed
        // from it cannot outlive `self`).
        let _ = unsafe { mm::munmap(self.base.cast(), self.slots * SLOT_BYTES) };
        if self.owner {
            let _ = shm::unlink(self.name.as_str());
        }
    }
}

/// The waiter's side: "I am about to block".
#[inline]
pub fn announce_sleep(flag: &AtomicU32) {
    flag.store(1, Ordering::SeqCst);
    fence(Ordering::SeqCst);
}

/// The waiter's side after waking or finding data.
#[inline]
pub fn announce_awake(flag: &AtomicU32) {
    flag.store(0, Ordering::Relaxed);
}

/// The notifier's side, after publishing: does the reader need a wake-up?
#[inline]
pub fn is_sleeping(flag: &AtomicU32) -> bool {
    fence(Ordering::SeqCst);
    flag.load(Ordering::SeqCst) != 0
}

/// How a [`sleep_on`] ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Slept {
    /// A notifier cleared the flag (or it was clear already, or a signal came): look again.
    Woken,
    /// The timeout passed.
    TimedOut,
    /// The kernel refused the futex: block some other way.
    Unsupported,
}

/// The waiter's side, after [`announce_sleep`] and a last look at its condition: blocks on its
/// own flag word (a shared, not process-private, futex: the board is mapped by every process
/// of the run) until a notifier clears it with [`wake_sleeper`] or `timeout` passes. A
/// notifier that cleared the flag between the last look and this call makes the kernel return
/// at once (the word is no longer 1), so no wake-up is lost.
pub fn sleep_on(flag: &AtomicU32, timeout: std::time::Duration) -> Slept {
    use rustix::thread::futex;
    let ts = futex::Timespec {
        tv_sec: i64::try_from(timeout.as_secs()).unwrap_or(i64::MAX),
        tv_nsec: i64::from(timeout.subsec_nanos()),
    };
    match futex::wait(flag, futex::Flags::empty(), 1, Some(&ts)) {
        Ok(()) => Slept::Woken,
        Err(Errno::TIMEDOUT) => Slept::TimedOut,
        Err(Errno::AGAIN | Errno::INTR) => Slept::Woken,
        Err(_) => Slept::Unsupported,
    }
}

/// The notifier's side, after publishing: wakes the flag's owner if it is about to block or
/// blocks ([`sleep_on`]); true if it did. Clearing the flag first means that of several
/// notifiers only the first makes the system call.
#[inline]
pub fn wake_sleeper(flag: &AtomicU32) -> bool {
    if !is_sleeping(flag) || flag.swap(0, Ordering::SeqCst) == 0 {
        return false;
    }
    // At most one process (the slot's owner) waits on the word.
    let _ = rustix::thread::futex::wake(flag, rustix::thread::futex::Flags::empty(), 1);
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_sleeper_on_its_flag_is_woken_by_the_notifier_and_only_then() {
        use std::time::{Duration, Instant};
        let run = RunId::random();
        let board = Arc::new(SleepBoard::create(run, 2).unwrap());
        let flag = board.flag(0).unwrap();
        assert!(!wake_sleeper(flag), "nobody sleeps: no wake-up");
        announce_sleep(flag);
        let start = Instant::now();
        assert_eq!(sleep_on(flag, Duration::from_millis(30)), Slept::TimedOut);
        assert!(start.elapsed() >= Duration::from_millis(30));
        // A notifier that came between the last look and the sleep: back at once.
        assert!(wake_sleeper(flag));
        assert!(!wake_sleeper(flag), "the first notifier cleared the flag");
        let start = Instant::now();
        assert_eq!(sleep_on(flag, Duration::from_secs(5)), Slept::Woken);
        assert!(start.elapsed() < Duration::from_secs(1));
        // Across a mapping of its own, as between processes.
        let other = SleepBoard::open(run, 2).unwrap();
        announce_sleep(flag);
        let sleeper = std::thread::spawn({
            let board = board.clone();
            move || {
                let start = Instant::now();
                let slept = sleep_on(board.flag(0).unwrap(), Duration::from_secs(5));
                (slept, start.elapsed())
            }
        });
        std::thread::sleep(Duration::from_millis(50));
        assert!(wake_sleeper(other.flag(0).unwrap()));
        let (slept, took) = sleeper.join().unwrap();
        assert_eq!(slept, Slept::Woken);
        assert!(took < Duration::from_secs(2), "woken after {took:?}");
    }

    #[test]
    fn board_is_shared_and_removed_by_its_creator() {
        let run = RunId::random();
        let a = SleepBoard::create(run, 3).unwrap();
        let b = SleepBoard::open(run, 3).unwrap();
        assert!(
            SleepBoard::open(run, 4).is_err(),
            "size mismatch must be refused"
        );
        announce_sleep(a.flag(2).unwrap());
        assert!(is_sleeping(b.flag(2).unwrap()));
        announce_awake(b.flag(2).unwrap());
        assert!(!is_sleeping(a.flag(2).unwrap()));
        assert!(a.flag(3).is_none());
        let a = Arc::new(a);
        let ring = Doorbell::new(a.clone(), 1, Counter::Stream).unwrap();
        let b = Arc::new(b);
        let reader = Doorbell::new(b.clone(), 1, Counter::Stream).unwrap();
        let other = Doorbell::new(b.clone(), 1, Counter::Telemetry).unwrap();
        assert!(!reader.rung(0));
        ring.ring(1);
        assert!(reader.rung(0) && !reader.rung(1));
        assert!(!other.rung(0), "counters of a slot are separate");
        assert!(
            !is_sleeping(b.flag(1).unwrap()),
            "counters do not touch the flag"
        );
        assert!(Doorbell::new(b.clone(), 3, Counter::Stream).is_none());
        let tally = WaitTally {
            polled_hits: 7,
            polled_then_blocked: 3,
            blocked_unpolled: 2,
            long_yields: 1,
        };
        a.publish_tally(1, &tally);
        assert_eq!(b.tally(1), tally);
        assert_eq!(b.tally(0), WaitTally::default(), "slots are separate");
        assert!(
            reader.rung(0) && !reader.rung(1),
            "tallies leave the counters alone"
        );
        drop((ring, reader, other));
        let (a, b) = (Arc::into_inner(a).unwrap(), Arc::into_inner(b).unwrap());
        let path = format!("/dev/shm/{}sleepers", run.prefix());
        assert!(std::path::Path::new(&path).exists());
        drop(b);
        drop(a);
        assert!(!std::path::Path::new(&path).exists());
        assert!(SleepBoard::open(run, 3).is_err());
    }
}
