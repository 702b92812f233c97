//! Ctrl-C (SIGINT) and SIGTERM (a cluster's time limit) set a stop flag: the
//! batch then finishes the stacks in flight, starts no more and writes its
//! report. A second signal ends the process at once (the default action).
//!
//! Unix only, through the C library's `signal()` that std already links; on
//! other systems the signals keep their default action. (The `ctrlc` crate
//! would give the same on every platform: `ctrlc::set_handler(move ||
//! stop.store(true, Ordering::SeqCst))`.)

use std::sync::atomic::AtomicBool;
use std::sync::Arc;

/// Sets `stop` when SIGINT or SIGTERM arrives. Only the first call installs.
pub fn on_interrupt(stop: Arc<AtomicBool>) {
    imp::install(stop);
}

#[cfg(unix)]
mod imp {
    use std::os::raw::c_int;
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::{Arc, OnceLock};

    const SIGINT: c_int = 2;
    const SIGTERM: c_int = 15;
    const SIG_DFL: usize = 0;

    extern "C" {
        /// `sighandler_t signal(int, sighandler_t)`; a handler is a pointer.
        fn signal(signum: c_int, handler: usize) -> usize;
    }

    static STOP: OnceLock<Arc<AtomicBool>> = OnceLock::new();

    /// Async-signal-safe: an atomic load, an atomic store and `signal()`.
    extern "C" fn handler(sig: c_int) {
        if let Some(stop) = STOP.get() {
            stop.store(true, Ordering::SeqCst);
        }
        // SAFETY: `signal` is async-signal-safe; SIG_DFL restores the default.
        unsafe {
            signal(sig, SIG_DFL);
        }
    }

    pub fn install(stop: Arc<AtomicBool>) {
        if STOP.set(stop).is_err() {
            return;
        }
        let h = handler as extern "C" fn(c_int) as usize;
        // SAFETY: `handler` has the C signature `void (*)(int)` and only
        // touches the static set above.
        unsafe {
            signal(SIGINT, h);
            signal(SIGTERM, h);
        }
    }
}

#[cfg(not(unix))]
mod imp {
    use std::sync::atomic::AtomicBool;
    use std::sync::Arc;

    pub fn install(_stop: Arc<AtomicBool>) {}
}
