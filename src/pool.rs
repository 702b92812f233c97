//! Waiting for work done on the rayon pool, and locks shared with it.

use crossbeam_channel::{Receiver, TryRecvError};

/// The next message of `rx`, or `None` once every sender is gone. Outside the
/// pool a plain blocking wait. On a pool thread (a caller that is itself in a
/// rayon job) a blocking wait could hold the very thread the sender's job
/// needs (a pool of one), so it runs the pool's other jobs meanwhile.
pub(crate) fn recv_helping_pool<T>(rx: &Receiver<T>) -> Option<T> {
    if rayon::current_thread_index().is_none() {
        return rx.recv().ok();
    }
    loop {
        match rx.try_recv() {
            Ok(message) => return Some(message),
            Err(TryRecvError::Disconnected) => return None,
            Err(TryRecvError::Empty) => {}
        }
        if rayon::yield_now() != Some(rayon::Yield::Executed) {
            std::thread::yield_now();
        }
    }
}

/// Locks `m`, taking the data of a lock poisoned by a panicking job: every
/// user of this keeps its data consistent between its own statements (a
/// job that panics has released the lock before, or holds no half-made
/// change), and the panic itself reaches the caller another way.
pub(crate) fn lock<T>(m: &std::sync::Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}
