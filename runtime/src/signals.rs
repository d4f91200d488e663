//! SIGINT and SIGTERM become a flag the long-running loops poll, so every process stops at a
//! step boundary, flushes what it has and exits with 128 + signal. One handler per process.

use std::sync::atomic::{AtomicI32, Ordering};

static RECEIVED: AtomicI32 = AtomicI32::new(0);

extern "C" fn on_signal(sig: libc::c_int) {
    // Only an atomic store: async-signal-safe.
    RECEIVED.store(sig, Ordering::SeqCst);
}

/// Installs the handler with plain `libc::sigaction`: the flags must be empty. Without
/// `SA_RESTART` a blocking wait (iceoryx2's event wait, a sleep) returns `EINTR` at the
/// signal, so the loop sees the flag at once. `signal-hook` (and tokio through it) always
/// installs with `SA_RESTART`, and rustix has no `sigaction`.
pub fn install() {
    for sig in [libc::SIGINT, libc::SIGTERM] {
        // SAFETY: the handler only stores to an atomic; sigaction is given a zeroed, valid struct.
        unsafe {
            let mut action: libc::sigaction = std::mem::zeroed();
            action.sa_sigaction = on_signal as *const () as usize;
            libc::sigemptyset(&mut action.sa_mask);
            libc::sigaction(sig, &action, std::ptr::null_mut());
        }
    }
}

/// The signal received, if any.
pub fn received() -> Option<i32> {
    match RECEIVED.load(Ordering::SeqCst) {
        0 => None,
        s => Some(s),
    }
}

/// 128 + the signal (130 for SIGINT, 143 for SIGTERM).
pub fn exit_code() -> u8 {
    received().map_or(130, |s| (128 + s).clamp(0, 255) as u8)
}
