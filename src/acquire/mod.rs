//! The real-time acquisition front end: z-tagged camera frames in, one AIF +
//! HEIGHT result per sweep out, without ever blocking the camera.
//!
//! Paper B §2.1: a 1000 fps camera watches while a piezo swings the objective
//! cyclically up and down over SWING µm; each one-way sweep gives the N =
//! 30·FRAME planes, `d = SWING/N` apart (Eq. 2), of one AIF image
//! (30/FRAME per second, Eq. 3). An acquisition app hands every frame, with
//! the focal z read back from the focus drive, to [`Pipeline::push`]:
//!
//! 1. [`Segmenter`] bins z into the planes of the SWING and finds where a
//!    sweep ends (all planes filled, the end plane reached, a reversal beyond
//!    a small hysteresis, z leaving the range); frames on a plane already
//!    filled and frames outside the range follow [`Duplicates`] and
//!    [`OutOfRange`], and are counted.
//! 2. `push` copies the camera's (possibly row-padded, [`StridedFrame`])
//!    buffer into one of a fixed number of preallocated frames — the ring —
//!    and returns; it allocates nothing. When every buffer is in use,
//!    [`BackPressure`] decides: wait, drop the oldest sweep, or drop this
//!    frame. Every drop is counted in [`Stats`].
//! 3. A worker thread feeds the frames to a [`Stacker`] (CPU by default, any
//!    [`Backend`]) and delivers a [`SweepResult`] per sweep, through a bounded
//!    channel ([`Results`]) or a callback, reusing result buffers
//!    ([`Stacker::finish_into`]) where it can.
//!    With [`AcquireConfig::align_table`] (a calibrated [`AlignTable`],
//!    `allfocus align --calibrate`) each frame is first warped by its
//!    plane's transform ([`Stacker::push_warped`]), which corrects a focus
//!    breathing that repeats from sweep to sweep.
//!
//! ```
//! use allfocus::acquire::{AcquireConfig, Pipeline, Pushed, StridedFrame};
//! use allfocus::{PixelFormat, StackConfig};
//! let (w, h, stride) = (64u32, 48u32, 80usize); // rows padded to 80 bytes
//! let stack = StackConfig::new(w, h, PixelFormat::Gray8, 30).with_swing(80.0);
//! let mut pipeline = Pipeline::new(AcquireConfig::new(stack))?;
//! let d = 80.0 / 30.0;
//! let buffer = vec![0u8; stride * h as usize];
//! for k in 0..30 {
//!     // The focus drive reads back the middle of plane k.
//!     let z = (k as f32 + 0.5) * d;
//!     let frame = StridedFrame::new(&buffer, w, h, stride, PixelFormat::Gray8)?;
//!     assert!(matches!(pipeline.push(frame, z)?, Pushed::Queued { .. }));
//! }
//! let sweep = pipeline.recv()?; // all 30 planes filled: the sweep is complete
//! assert_eq!(sweep.result.planes_pushed, 30);
//! let closed = pipeline.close()?;
//! assert_eq!(closed.stats.dropped_frames, 0);
//! # Ok::<(), allfocus::Error>(())
//! ```
//!
//! Threads: `push`, `end_sweep` and `close` take `&mut self` (one producer,
//! the camera's thread); [`Pipeline::results`] hands out a clonable receiver
//! for other threads. Closing (or dropping) the pipeline processes every
//! frame already queued, then ends the sweep in progress as [`OnClose`] says,
//! and joins the worker.
//!
//! Latency: a sweep that ends by being complete or by reaching its end plane
//! is finished as soon as the worker has stacked its last frame, so the
//! latency is the processing of that frame, the frames still batched in the
//! stacker (`stack::cpu::BATCH`) and the finalisation. A sweep that ends by a
//! reversal or by z leaving the range is known to have ended only on the next
//! frame (one frame interval later).

mod latency;
pub mod live;
mod policy;
mod ring;
mod segment;
mod worker;

use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, Sender};

pub use latency::MaxLatency;
#[doc(hidden)]
pub use latency::{Clock, Work, WorkHook};
pub use policy::{BackPressure, Duplicates, OnClose, OutOfRange, Stats};
pub use ring::{bytes_per_pixel, StridedFrame};
pub use segment::{Action, Ended, Segmenter, Skip, Step, SweepDirection, SweepEnd, ZBins};
pub use worker::global_sharpness;

use crate::align::table::AlignTable;
use crate::error::{Error, Result};
use crate::stack::{Backend, StackConfig, StackResult, Stacker};
use latency::SharedBound;
use policy::{add, Counters};
use ring::{Item, Ring, Slot};
use worker::{Sink, Worker};

/// Everything that defines a [`Pipeline`]. [`AcquireConfig::new`] gives the
/// defaults listed on each field.
#[derive(Debug, Clone, PartialEq)]
pub struct AcquireConfig {
    /// Frame size and format, N, SWING and the focus measure.
    pub stack: StackConfig,
    /// Where the stacker runs (default [`Backend::Cpu`]).
    pub backend: Backend,
    /// z of the lower edge of plane 0, µm (default 0). Plane k covers
    /// `[z0 + k·d, z0 + (k+1)·d)`; use `−d/2` when the drive reports plane
    /// centres `k·d`.
    pub z0_um: f32,
    /// How far z must turn back to count as a reversal, µm (default `None`:
    /// d/2).
    pub hysteresis_um: Option<f32>,
    /// Frames on a filled plane (default [`Duplicates::KeepSharper`]).
    pub duplicates: Duplicates,
    /// Frames outside the range (default [`OutOfRange::Drop`]).
    pub out_of_range: OutOfRange,
    /// When the ring is full (default [`BackPressure::DropOldestSweep`]).
    pub back_pressure: BackPressure,
    /// Preallocated frame buffers, at least 4. Default: four sweeps (4·N
    /// frames) but at most 64 MiB of them, and at least 16 — enough to ride
    /// out the worker being descheduled for a few sweeps (0.25 s at 512²,
    /// 1000 frames/s) without a drop.
    pub ring_frames: usize,
    /// Results waiting to be read before the oldest is dropped, at least 1
    /// (default 4).
    pub result_queue: usize,
    /// Sweeps with fewer planes stacked are discarded (counted), at least 1
    /// (default 1: every sweep comes out).
    pub min_planes: usize,
    /// The sweep in progress at close (default [`OnClose::Emit`]).
    pub on_close: OnClose,
    /// Let the stacker work off the frames it batches whenever the worker
    /// has nothing queued (default true): the sweep's end then has only its
    /// last frames and the finalisation left, which lowers the latency; a
    /// busy worker keeps whole batches.
    pub idle_flush: bool,
    /// A calibrated alignment table ([`AlignTable`], default `None`): each
    /// frame is warped by its plane's transform before it is stacked
    /// ([`Stacker::push_warped`]). Checked against `stack` (N and size).
    pub align_table: Option<Arc<AlignTable>>,
    /// How late a result may be (default [`MaxLatency::TwoSweeps`]): a sweep
    /// whose result the worker predicts later than this is shed whole, early
    /// (counted in [`Stats::shed_sweeps`]). Not under [`BackPressure::Block`].
    pub max_latency: MaxLatency,
    /// The time source (tests inject a fake one).
    #[doc(hidden)]
    pub clock: Clock,
    /// Called on the worker after each piece of work (tests: a slow stacker).
    #[doc(hidden)]
    pub work_hook: Option<WorkHook>,
}

impl AcquireConfig {
    pub fn new(stack: StackConfig) -> Self {
        let frame_bytes = (stack.pixels() * bytes_per_pixel(stack.format)).max(1);
        let ring_frames = (4 * stack.planes)
            .min((64 << 20) / frame_bytes)
            .clamp(16, 1024);
        AcquireConfig {
            stack,
            backend: Backend::Cpu,
            z0_um: 0.0,
            hysteresis_um: None,
            duplicates: Duplicates::KeepSharper,
            out_of_range: OutOfRange::Drop,
            back_pressure: BackPressure::DropOldestSweep,
            ring_frames,
            result_queue: 4,
            min_planes: 1,
            on_close: OnClose::Emit,
            idle_flush: true,
            align_table: None,
            max_latency: MaxLatency::TwoSweeps,
            clock: Clock::default(),
            work_hook: None,
        }
    }

    /// The configuration with results bounded to `max` after their sweep's
    /// last frame ([`AcquireConfig::max_latency`]).
    pub fn with_max_latency(mut self, max: Duration) -> Self {
        self.max_latency = MaxLatency::Within(max);
        self
    }

    /// The configuration with frames warped by `table` before stacking.
    pub fn with_align_table(mut self, table: impl Into<Arc<AlignTable>>) -> Self {
        self.align_table = Some(table.into());
        self
    }

    /// The z bins of this configuration.
    pub fn bins(&self) -> Result<ZBins> {
        ZBins::new(self.z0_um, self.stack.swing_um, self.stack.planes)
    }

    /// Rejects every configuration the pipeline cannot honour.
    pub fn validate(&self) -> Result<()> {
        self.stack.validate()?;
        let bins = self.bins()?;
        Segmenter::new(bins, self.hysteresis_um, self.duplicates, self.out_of_range)?;
        if self.ring_frames < 4 {
            return Err(Error::InvalidParameter(format!(
                "ring_frames {}: at least 4 frame buffers are needed",
                self.ring_frames
            )));
        }
        if self.result_queue == 0 {
            return Err(Error::InvalidParameter(
                "result_queue must hold at least 1 result".into(),
            ));
        }
        if self.min_planes == 0 || self.min_planes > self.stack.planes {
            return Err(Error::InvalidParameter(format!(
                "min_planes {} is outside 1..={}",
                self.min_planes, self.stack.planes
            )));
        }
        if let Some(t) = &self.align_table {
            t.check(&self.stack)?;
        }
        self.max_latency.validate()
    }
}

/// One sweep's result and its timing.
#[derive(Debug, Clone)]
pub struct SweepResult {
    /// Sweep number, from 0, in acquisition order (numbers of sweeps dropped
    /// or discarded are skipped).
    pub sweep: u64,
    pub direction: SweepDirection,
    /// Why the sweep ended.
    pub end: SweepEnd,
    /// AIF, HEIGHT, index, depth, confidence (`result.planes_pushed` < N
    /// when planes were missing).
    pub result: StackResult,
    /// When `push` was called for the sweep's first frame that reached the
    /// worker.
    pub first_frame_at: Instant,
    /// When `push` was called for its last frame that reached the worker.
    pub last_frame_at: Instant,
    /// When the result was ready (before it was sent).
    pub ready_at: Instant,
}

impl SweepResult {
    /// From the sweep's last frame pushed to its result ready.
    pub fn latency(&self) -> Duration {
        self.ready_at.saturating_duration_since(self.last_frame_at)
    }

    /// Every plane of the sweep was stacked.
    pub fn is_complete(&self) -> bool {
        self.result.planes_pushed == self.result.planes
    }
}

/// What `push` did with a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pushed {
    /// Copied into the ring, bound for `plane` of `sweep`.
    Queued { sweep: u64, plane: usize },
    /// Not stacked, by the duplicate or out-of-range policy.
    Skipped(Skip),
    /// Dropped by back-pressure.
    Dropped,
}

/// What [`Pipeline::close`] returns.
#[derive(Debug)]
pub struct Closed {
    pub stats: Stats,
    /// Results not yet read when the pipeline closed, the last sweep
    /// included (under [`OnClose::Emit`]).
    pub results: Vec<SweepResult>,
}

/// State shared by `push`, the worker and the result handles.
pub(crate) struct Shared {
    pub ring: Ring,
    pub counters: Counters,
    pub max_latency: SharedBound,
    last_error: Mutex<Option<String>>,
}

impl Shared {
    pub fn worker_error(&self, e: Error) {
        log::error!("acquire: {e}");
        add(&self.counters.worker_errors, 1);
        *self.last_error.lock().unwrap_or_else(|p| p.into_inner()) = Some(e.to_string());
    }

    fn last_error(&self) -> Option<String> {
        self.last_error
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }
}

/// A receiver of sweep results, clonable and sendable to other threads.
#[derive(Clone)]
pub struct Results {
    rx: Receiver<SweepResult>,
    recycle: Sender<StackResult>,
    shared: Arc<Shared>,
}

impl Results {
    /// Waits for the next result; [`Error::Stopped`] once the pipeline has
    /// closed and every result has been read.
    pub fn recv(&self) -> Result<SweepResult> {
        self.rx
            .recv()
            .map_err(|_| Error::Stopped("closed, no results left".into()))
    }

    /// The next result if one is ready.
    pub fn try_recv(&self) -> Option<SweepResult> {
        self.rx.try_recv().ok()
    }

    /// As [`Results::try_recv`], but [`Error::Stopped`] once the pipeline
    /// has closed and every result has been read.
    pub fn poll(&self) -> Result<Option<SweepResult>> {
        match self.rx.try_recv() {
            Ok(r) => Ok(Some(r)),
            Err(crossbeam_channel::TryRecvError::Empty) => Ok(None),
            Err(crossbeam_channel::TryRecvError::Disconnected) => {
                Err(Error::Stopped("closed, no results left".into()))
            }
        }
    }

    /// Waits up to `timeout`; `Ok(None)` on timeout, [`Error::Stopped`] as
    /// [`Results::recv`].
    pub fn recv_timeout(&self, timeout: Duration) -> Result<Option<SweepResult>> {
        match self.rx.recv_timeout(timeout) {
            Ok(r) => Ok(Some(r)),
            Err(crossbeam_channel::RecvTimeoutError::Timeout) => Ok(None),
            Err(crossbeam_channel::RecvTimeoutError::Disconnected) => {
                Err(Error::Stopped("closed, no results left".into()))
            }
        }
    }

    /// Gives a result's buffers back for the worker to reuse (optional; it
    /// saves the allocation of a new result per sweep).
    pub fn recycle(&self, result: StackResult) {
        let _ = self.recycle.try_send(result);
    }

    pub fn stats(&self) -> Stats {
        self.shared.counters.snapshot()
    }
}

/// The acquisition pipeline: segmentation and the ring on the caller's
/// thread, the stacker on a worker thread. See the module docs.
pub struct Pipeline {
    shared: Arc<Shared>,
    config: AcquireConfig,
    segmenter: Segmenter,
    results: Results,
    worker: Option<JoinHandle<()>>,
    /// Sweep of the last frame queued: only those get an End marker.
    queued_sweep: Option<u64>,
    /// A sweep that `DropOldestSweep` dropped while it was being pushed: the
    /// rest of its frames are dropped too.
    dropping: Option<u64>,
}

impl Pipeline {
    /// A pipeline with a stacker on `config.backend`; results come through
    /// [`Pipeline::recv`] and [`Pipeline::results`].
    pub fn new(config: AcquireConfig) -> Result<Self> {
        config.validate()?;
        let stacker = Stacker::new(config.stack, config.backend)?;
        Self::with_stacker(config, stacker)
    }

    /// A pipeline on a stacker the caller made (for instance on its own GPU
    /// context); `config.backend` is ignored, `config.stack` must match.
    pub fn with_stacker(config: AcquireConfig, stacker: Stacker) -> Result<Self> {
        let (tx, rx) = crossbeam_channel::bounded(config.result_queue);
        let (recycle_tx, recycle_rx) = crossbeam_channel::bounded(config.result_queue + 2);
        let sink = Sink::Channel {
            tx,
            rx: rx.clone(),
            recycle: recycle_rx,
        };
        Self::start(config, stacker, sink, rx, recycle_tx)
    }

    /// A pipeline that calls `callback` on the worker thread with each result
    /// (its buffers are reused for the next sweep, so nothing is allocated
    /// per sweep). The callback delays the next sweep by its own run time.
    /// [`Pipeline::recv`] and [`Pipeline::results`] get nothing in this mode
    /// ([`Error::Stopped`] at once).
    pub fn with_callback(
        config: AcquireConfig,
        callback: impl FnMut(&SweepResult) + Send + 'static,
    ) -> Result<Self> {
        config.validate()?;
        let stacker = Stacker::new(config.stack, config.backend)?;
        let (_, rx) = crossbeam_channel::bounded(1);
        let (recycle_tx, _) = crossbeam_channel::bounded(1);
        Self::start(
            config,
            stacker,
            Sink::Callback(Box::new(callback)),
            rx,
            recycle_tx,
        )
    }

    fn start(
        config: AcquireConfig,
        stacker: Stacker,
        sink: Sink,
        rx: Receiver<SweepResult>,
        recycle: Sender<StackResult>,
    ) -> Result<Self> {
        config.validate()?;
        if *stacker.config() != config.stack {
            return Err(Error::InvalidParameter(
                "the stacker's configuration differs from the pipeline's".into(),
            ));
        }
        let segmenter = Segmenter::new(
            config.bins()?,
            config.hysteresis_um,
            config.duplicates,
            config.out_of_range,
        )?;
        let s = &config.stack;
        let shared = Arc::new(Shared {
            ring: Ring::new(config.ring_frames, s.width, s.height, s.format)?,
            counters: Counters::default(),
            max_latency: SharedBound::new(config.max_latency),
            last_error: Mutex::new(None),
        });
        let worker = Worker::new(shared.clone(), stacker, &config, sink);
        let handle = std::thread::Builder::new()
            .name("allfocus-acquire".into())
            .spawn(move || worker.run())
            .map_err(|e| Error::Stopped(format!("cannot start the worker thread: {e}")))?;
        Ok(Pipeline {
            results: Results {
                rx,
                recycle,
                shared: shared.clone(),
            },
            shared,
            config,
            segmenter,
            worker: Some(handle),
            queued_sweep: None,
            dropping: None,
        })
    }

    pub fn config(&self) -> &AcquireConfig {
        &self.config
    }

    /// Changes [`AcquireConfig::max_latency`] from the next frame the
    /// worker takes on.
    pub fn set_max_latency(&mut self, max: MaxLatency) -> Result<()> {
        max.validate()?;
        self.shared.max_latency.set(max);
        self.config.max_latency = max;
        Ok(())
    }

    /// The segmenter's state (current sweep, direction).
    pub fn segmenter(&self) -> &Segmenter {
        &self.segmenter
    }

    /// Hands the frame taken at focal z (µm, from the focus drive) to the
    /// pipeline: segments it, copies it into the ring and returns. Waits only
    /// under [`BackPressure::Block`]. Errors: a frame of another size or
    /// format, or a pipeline that has stopped.
    pub fn push<'a>(&mut self, frame: impl Into<StridedFrame<'a>>, z_um: f32) -> Result<Pushed> {
        let pushed_at = self.config.clock.now();
        let frame = frame.into();
        let s = &self.config.stack;
        if frame.width() != s.width || frame.height() != s.height {
            return Err(Error::SizeMismatch {
                want_w: s.width,
                want_h: s.height,
                got_w: frame.width(),
                got_h: frame.height(),
            });
        }
        if frame.format() != s.format {
            return Err(Error::FormatMismatch {
                want: s.format,
                got: frame.format(),
            });
        }
        if self.worker.is_none() {
            return Err(Error::Stopped("closed".into()));
        }
        let shared = Arc::clone(&self.shared);
        let c = &shared.counters;
        add(&c.frames_in, 1);
        let step = self.segmenter.step(z_um);
        if let Some(e) = step.ended_before {
            self.end(e);
        }
        let outcome = match step.action {
            Action::Skip(why) => {
                add(
                    match why {
                        Skip::OutOfRange => &c.out_of_range,
                        Skip::Duplicate => &c.duplicates_dropped,
                    },
                    1,
                );
                Ok(Pushed::Skipped(why))
            }
            Action::Stack { sweep, plane, .. } => self.queue(frame, sweep, plane, pushed_at),
        };
        if let Some(e) = step.ends_after {
            self.end(e);
        }
        outcome
    }

    /// Ends the sweep in progress now ([`SweepEnd::Forced`]), for an app that
    /// knows better than the z readback (a trigger from the piezo controller).
    pub fn end_sweep(&mut self) {
        if let Some(e) = self.segmenter.end_sweep() {
            self.end(e);
        }
    }

    /// Tells the worker a sweep has ended, if it has any frame of it.
    fn end(&mut self, e: Ended) {
        if self.dropping == Some(e.sweep) {
            self.dropping = None;
            return;
        }
        if self.queued_sweep == Some(e.sweep) {
            self.shared.ring.enqueue([Item::End {
                sweep: e.sweep,
                end: e.end,
                direction: e.direction,
            }]);
        }
    }

    fn queue(
        &mut self,
        frame: StridedFrame<'_>,
        sweep: u64,
        plane: usize,
        pushed_at: Instant,
    ) -> Result<Pushed> {
        let shared = Arc::clone(&self.shared);
        let (c, ring) = (&shared.counters, &shared.ring);
        if self.dropping == Some(sweep) {
            add(&c.dropped_frames, 1);
            return Ok(Pushed::Dropped);
        }
        let mut st = ring.lock();
        if st.shed == Some(sweep) {
            drop(st);
            add(&c.dropped_frames, 1);
            return Ok(Pushed::Dropped);
        }
        let mut blocked: Option<Instant> = None;
        let mut buffer = loop {
            if !st.worker_alive {
                return Err(self.stopped());
            }
            if let Some(b) = st.free.pop() {
                break b;
            }
            match self.config.back_pressure {
                BackPressure::Block => {
                    if blocked.is_none() {
                        blocked = Some(Instant::now());
                        add(&c.blocked_pushes, 1);
                    }
                    st = ring.wait_space(st);
                }
                BackPressure::DropNewestFrame => {
                    add(&c.dropped_frames, 1);
                    return Ok(Pushed::Dropped);
                }
                BackPressure::DropOldestSweep => match st.drop_oldest_sweep() {
                    Some((oldest, n)) => {
                        add(&c.dropped_frames, n as u64);
                        add(&c.sweeps_dropped, 1);
                        if oldest == sweep {
                            self.dropping = Some(sweep);
                            add(&c.dropped_frames, 1);
                            return Ok(Pushed::Dropped);
                        }
                    }
                    // Every buffer is with the worker: nothing to reclaim.
                    None => {
                        add(&c.dropped_frames, 1);
                        return Ok(Pushed::Dropped);
                    }
                },
            }
        };
        drop(st);
        if let Some(t) = blocked {
            add(&c.blocked_us, t.elapsed().as_micros() as u64);
        }
        if let Err(e) = frame.copy_into(&mut buffer) {
            ring.give_back(buffer);
            return Err(e);
        }
        let slot = Slot {
            frame: buffer,
            sweep,
            plane,
            pushed_at,
        };
        // None: the worker shed the sweep during the copy.
        let Some(queued) = ring.enqueue_frame(slot) else {
            add(&c.dropped_frames, 1);
            return Ok(Pushed::Dropped);
        };
        add(&c.frames_queued, 1);
        c.ring_high_water
            .fetch_max(queued as u64, std::sync::atomic::Ordering::Relaxed);
        self.queued_sweep = Some(sweep);
        Ok(Pushed::Queued { sweep, plane })
    }

    fn stopped(&self) -> Error {
        match self.shared.last_error() {
            Some(e) => Error::Stopped(format!("the worker thread ended ({e})")),
            None => Error::Stopped("the worker thread ended".into()),
        }
    }

    /// A receiver for other threads.
    pub fn results(&self) -> Results {
        self.results.clone()
    }

    /// [`Results::recv`] on the pipeline's own receiver.
    pub fn recv(&self) -> Result<SweepResult> {
        self.results.recv()
    }

    /// [`Results::try_recv`].
    pub fn try_recv(&self) -> Option<SweepResult> {
        self.results.try_recv()
    }

    /// [`Results::recv_timeout`].
    pub fn recv_timeout(&self, timeout: Duration) -> Result<Option<SweepResult>> {
        self.results.recv_timeout(timeout)
    }

    /// [`Results::recycle`].
    pub fn recycle(&self, result: StackResult) {
        self.results.recycle(result)
    }

    pub fn stats(&self) -> Stats {
        self.shared.counters.snapshot()
    }

    /// The last error the stacker reported on the worker, if any (each is
    /// also counted in [`Stats::worker_errors`]).
    pub fn last_worker_error(&self) -> Option<String> {
        self.shared.last_error()
    }

    /// Stops accepting frames, lets the worker process every frame queued,
    /// ends the sweep in progress as [`AcquireConfig::on_close`] says and
    /// joins the worker. Results stay readable through [`Pipeline::recv`]
    /// and every [`Results`] handle. Idempotent; `push` fails afterwards.
    pub fn shutdown(&mut self) -> Result<Stats> {
        let Some(handle) = self.worker.take() else {
            return Ok(self.stats());
        };
        if let Some(e) = self.segmenter.end_sweep() {
            match self.config.on_close {
                OnClose::Emit => self.end(Ended {
                    end: SweepEnd::Closed,
                    ..e
                }),
                OnClose::Discard => {
                    if self.queued_sweep == Some(e.sweep) && self.dropping != Some(e.sweep) {
                        self.shared.ring.enqueue([Item::Discard {
                            sweep: e.sweep,
                            closing: true,
                        }]);
                    }
                }
            }
        }
        self.shared.ring.lock().closing = true;
        self.shared.ring.work.notify_all();
        if handle.join().is_err() {
            return Err(Error::Stopped("the worker thread panicked".into()));
        }
        Ok(self.stats())
    }

    /// [`Pipeline::shutdown`], then every result not yet read.
    pub fn close(mut self) -> Result<Closed> {
        let stats = self.shutdown()?;
        let results = std::iter::from_fn(|| self.results.try_recv()).collect();
        Ok(Closed { stats, results })
    }
}

impl Drop for Pipeline {
    fn drop(&mut self) {
        let _ = self.shutdown();
    }
}
