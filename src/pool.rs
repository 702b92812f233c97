//! Waiting for work done on the rayon pool.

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
