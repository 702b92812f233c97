//! The policies of the acquisition front end and the counters that report
//! every frame they did not stack.

use std::sync::atomic::{AtomicU64, Ordering::Relaxed};

use serde::Serialize;

/// What `push` does when every ring buffer is in use (processing has fallen
/// behind the camera).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum BackPressure {
    /// Wait for the worker to free a buffer. Nothing is dropped, but the
    /// camera's thread stalls.
    Block,
    /// Drop every queued frame of the oldest sweep in the ring, and the rest
    /// of that sweep if it is the one being pushed; a sweep the worker had
    /// started is discarded. Every result that comes out is a whole sweep,
    /// and the freshest. `push` never waits.
    DropOldestSweep,
    /// Drop the frame being pushed. The sweep it belonged to comes out with
    /// that plane missing. `push` never waits.
    DropNewestFrame,
}

/// What happens to a frame whose plane is already filled in its sweep
/// (turnaround frames, jitter, a camera faster than SWING/d).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Duplicates {
    /// Frames on the same plane in a row are compared by [`global_sharpness`]
    /// and the sharper one is stacked (the worker holds each frame back by one
    /// frame to allow this; at a sweep's end nothing is held back, but a
    /// worker busy near the end starts on the last frames up to one frame
    /// later). A later frame on a plane filled before another plane was
    /// stacked is dropped, as with `KeepFirst`.
    ///
    /// [`global_sharpness`]: super::global_sharpness
    KeepSharper,
    /// The first frame on a plane is stacked; later ones are dropped. Frames
    /// are stacked as soon as the worker takes them (the lowest latency).
    KeepFirst,
}

/// What happens to a frame whose z is outside `[z0, z0 + SWING)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum OutOfRange {
    /// The frame is dropped and the sweep in progress ends
    /// ([`super::SweepEnd::LeftRange`]).
    Drop,
    /// The frame counts as taken at the nearest end plane (then the
    /// duplicate policy applies). Non-finite z is still dropped.
    Clamp,
}

/// What closing (or dropping) the pipeline does with a sweep in progress.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum OnClose {
    /// Emit it as a (possibly partial) result ([`super::SweepEnd::Closed`]).
    Emit,
    /// Discard it (counted in [`Stats::sweeps_discarded`]).
    Discard,
}

/// Counters of the front end, read with [`super::Pipeline::stats`]. Every
/// valid frame pushed is counted exactly once in one of `out_of_range`,
/// `duplicates_dropped`, `duplicates_replaced`, `dropped_frames`,
/// `discarded_frames` or `frames_stacked` once the pipeline is closed (see
/// [`Stats::unaccounted`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct Stats {
    /// Valid frames pushed.
    pub frames_in: u64,
    /// Frames copied into the ring.
    pub frames_queued: u64,
    /// Frames fed to the stacker.
    pub frames_stacked: u64,
    /// Frames dropped by back-pressure (either drop policy) or shed with
    /// their sweep (the latency bound), never stacked.
    pub dropped_frames: u64,
    /// Sweeps dropped whole or in part by [`BackPressure::DropOldestSweep`]
    /// or shed by the latency bound (`shed_sweeps`).
    pub sweeps_dropped: u64,
    /// Sweeps shed, whole or in part, because their result would have come
    /// later than [`super::AcquireConfig::max_latency`] (also counted in
    /// `sweeps_dropped`, their frames in `dropped_frames`).
    pub shed_sweeps: u64,
    /// Frames dropped because their plane was already filled.
    pub duplicates_dropped: u64,
    /// Frames that lost the sharpness comparison of [`Duplicates::KeepSharper`].
    pub duplicates_replaced: u64,
    /// Frames with z outside the range (or not finite).
    pub out_of_range: u64,
    /// Frames queued but not stacked because their sweep was discarded.
    pub discarded_frames: u64,
    /// Sweeps whose result was delivered.
    pub sweeps_out: u64,
    /// Sweeps finished but discarded: fewer planes than `min_planes`, or
    /// in progress at close under [`OnClose::Discard`].
    pub sweeps_discarded: u64,
    /// Results dropped because the result queue was full (the consumer did
    /// not keep up); the oldest unread one goes.
    pub results_dropped: u64,
    /// Pushes that had to wait under [`BackPressure::Block`].
    pub blocked_pushes: u64,
    /// Total time pushes waited under [`BackPressure::Block`], µs.
    pub blocked_us: u64,
    /// Errors of the stacker on the worker (the last one is kept, see
    /// [`super::Pipeline::last_worker_error`]).
    pub worker_errors: u64,
    /// Most frames waiting in the ring at once.
    pub ring_high_water: u64,
}

impl Stats {
    /// Frames pushed but not accounted for by any counter; 0 once the
    /// pipeline is closed (frames in flight otherwise).
    pub fn unaccounted(&self) -> i64 {
        self.frames_in as i64
            - (self.out_of_range
                + self.duplicates_dropped
                + self.duplicates_replaced
                + self.dropped_frames
                + self.discarded_frames
                + self.frames_stacked) as i64
    }
}

/// The live counters behind [`Stats`], shared by `push` and the worker.
#[derive(Debug, Default)]
pub(crate) struct Counters {
    pub frames_in: AtomicU64,
    pub frames_queued: AtomicU64,
    pub frames_stacked: AtomicU64,
    pub dropped_frames: AtomicU64,
    pub sweeps_dropped: AtomicU64,
    pub shed_sweeps: AtomicU64,
    pub duplicates_dropped: AtomicU64,
    pub duplicates_replaced: AtomicU64,
    pub out_of_range: AtomicU64,
    pub discarded_frames: AtomicU64,
    pub sweeps_out: AtomicU64,
    pub sweeps_discarded: AtomicU64,
    pub results_dropped: AtomicU64,
    pub blocked_pushes: AtomicU64,
    pub blocked_us: AtomicU64,
    pub worker_errors: AtomicU64,
    pub ring_high_water: AtomicU64,
}

/// `counter += n`.
pub(crate) fn add(counter: &AtomicU64, n: u64) {
    counter.fetch_add(n, Relaxed);
}

impl Counters {
    pub fn snapshot(&self) -> Stats {
        let g = |c: &AtomicU64| c.load(Relaxed);
        Stats {
            frames_in: g(&self.frames_in),
            frames_queued: g(&self.frames_queued),
            frames_stacked: g(&self.frames_stacked),
            dropped_frames: g(&self.dropped_frames),
            sweeps_dropped: g(&self.sweeps_dropped),
            shed_sweeps: g(&self.shed_sweeps),
            duplicates_dropped: g(&self.duplicates_dropped),
            duplicates_replaced: g(&self.duplicates_replaced),
            out_of_range: g(&self.out_of_range),
            discarded_frames: g(&self.discarded_frames),
            sweeps_out: g(&self.sweeps_out),
            sweeps_discarded: g(&self.sweeps_discarded),
            results_dropped: g(&self.results_dropped),
            blocked_pushes: g(&self.blocked_pushes),
            blocked_us: g(&self.blocked_us),
            worker_errors: g(&self.worker_errors),
            ring_high_water: g(&self.ring_high_water),
        }
    }
}
