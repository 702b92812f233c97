//! The worker thread: takes frames off the ring in order, keeps the sharper of
//! two frames on one plane, feeds the [`Stacker`] and delivers one result per
//! sweep.

use std::sync::Arc;
use std::time::Instant;

use crossbeam_channel::{Receiver, Sender, TrySendError};

use super::latency::{Clock, Estimate, Work, WorkHook};
use super::policy::add;
use super::ring::{Item, Slot};
use super::segment::{SweepDirection, SweepEnd};
use super::{AcquireConfig, BackPressure, Duplicates, Shared, SweepResult};
use crate::align::table::AlignTable;
use crate::frame::{FrameView, PixelSlice};
use crate::stack::{StackResult, Stacker};

/// A cheap global sharpness score of a frame: the sum of absolute differences
/// between horizontal and vertical neighbours on every other row (the green
/// sample of RGB). Used only to choose between two frames of one plane
/// ([`super::Duplicates::KeepSharper`]); about one add per pixel.
pub fn global_sharpness(frame: FrameView<'_>) -> u64 {
    let (w, h) = (frame.width() as usize, frame.height() as usize);
    match frame.pixels() {
        PixelSlice::Gray8(s) => gradient_sum(s, w, h, 1, 0),
        PixelSlice::Gray16(s) => gradient_sum(s, w, h, 1, 0),
        PixelSlice::Rgb8(s) => gradient_sum(s, w, h, 3, 1),
    }
}

fn gradient_sum<T: Copy + Into<u32>>(
    s: &[T],
    w: usize,
    h: usize,
    channels: usize,
    c: usize,
) -> u64 {
    let row = w * channels;
    let diff = |(&a, &b): (&T, &T)| a.into().abs_diff(b.into()) as u64;
    let mut total = 0u64;
    for y in (0..h).step_by(2) {
        let here = &s[y * row..][..row];
        let below = &s[(y + 1).min(h - 1) * row..][..row];
        let samples = here[c..].iter().step_by(channels);
        let vertical: u64 = samples
            .clone()
            .zip(below[c..].iter().step_by(channels))
            .map(diff)
            .sum();
        let horizontal: u64 = samples.clone().zip(samples.skip(1)).map(diff).sum();
        total += vertical + horizontal;
    }
    total
}

/// Where results go.
pub(crate) enum Sink {
    /// A bounded channel; when it is full the oldest unread result is dropped.
    Channel {
        tx: Sender<SweepResult>,
        rx: Receiver<SweepResult>,
        recycle: Receiver<StackResult>,
    },
    /// Called on the worker thread; the result's buffers are reused after.
    Callback(Box<dyn FnMut(&SweepResult) + Send>),
}

/// The frame held back by one, so a second frame on its plane can replace it.
struct Pending {
    slot: Slot,
    sharpness: Option<u64>,
}

/// The sweep the worker is assembling.
struct Current {
    sweep: u64,
    pending: Option<Pending>,
    first_at: Instant,
    last_at: Instant,
    /// Frames of the sweep taken off the ring so far.
    taken: usize,
}

pub(crate) struct Worker {
    shared: Arc<Shared>,
    stacker: Stacker,
    min_planes: usize,
    /// Hold each frame back by one ([`super::Duplicates::KeepSharper`]).
    hold_back: bool,
    idle_flush: bool,
    /// Warps each frame by its plane's tables before stacking.
    align_table: Option<Arc<AlignTable>>,
    sink: Sink,
    current: Option<Current>,
    /// A result whose buffers the next finish reuses.
    spare: Option<StackResult>,
    clock: Clock,
    work_hook: Option<WorkHook>,
    /// Sweeps predicted late are shed (every policy but `Block`).
    shedding: bool,
    estimate: Estimate,
    /// The last sweep shed: its frames are dropped.
    shed: Option<u64>,
    /// The stacker has been finished at least once.
    finished: bool,
}

/// Marks the worker gone when its thread ends, however it ends, so that a
/// blocked `push` wakes up and reports [`crate::Error::Stopped`].
struct AliveGuard(Arc<Shared>);

impl Drop for AliveGuard {
    fn drop(&mut self) {
        self.0.ring.lock().worker_alive = false;
        self.0.ring.space.notify_all();
    }
}

impl Worker {
    pub fn new(shared: Arc<Shared>, stacker: Stacker, config: &AcquireConfig, sink: Sink) -> Self {
        Worker {
            shared,
            stacker,
            min_planes: config.min_planes,
            hold_back: config.duplicates == Duplicates::KeepSharper,
            idle_flush: config.idle_flush,
            align_table: config.align_table.clone(),
            sink,
            current: None,
            spare: None,
            clock: config.clock.clone(),
            work_hook: config.work_hook.clone(),
            shedding: config.back_pressure != BackPressure::Block,
            estimate: Estimate::new(config.stack.planes),
            shed: None,
            finished: false,
        }
    }

    fn done(&self, w: Work) {
        if let Some(h) = &self.work_hook {
            h.call(w);
        }
    }

    /// The ring's next item. While there is none, the stacker works off its
    /// batch (`idle_flush`), rather than at the sweep's end, where it would
    /// add to the latency.
    fn next_item(&mut self) -> Option<Item> {
        let (idle_flush, stacker) = (self.idle_flush, &mut self.stacker);
        self.shared.ring.next(|| {
            if idle_flush {
                stacker.flush()
            }
        })
    }

    /// Runs until the pipeline closes and the ring is drained.
    pub fn run(mut self) {
        let _guard = AliveGuard(self.shared.clone());
        while let Some(item) = self.next_item() {
            match item {
                Item::Frame(slot) => self.on_frame(slot),
                Item::End {
                    sweep,
                    end,
                    direction,
                } => {
                    if self.current.as_ref().is_some_and(|c| c.sweep == sweep) {
                        self.finish(end, direction);
                    }
                }
                Item::Discard { sweep, closing } => {
                    if self.current.as_ref().is_some_and(|c| c.sweep == sweep) {
                        self.discard(closing);
                    }
                }
            }
        }
        // Every sweep gets an End or a Discard before closing; this is a
        // safety net only.
        if self.current.is_some() {
            self.finish(SweepEnd::Closed, SweepDirection::Unknown);
        }
    }

    fn on_frame(&mut self, slot: Slot) {
        if self.shed == Some(slot.sweep) {
            add(&self.shared.counters.dropped_frames, 1);
            self.shared.ring.give_back(slot.frame);
            return;
        }
        if let Some(c) = self.current.as_ref().filter(|c| c.sweep != slot.sweep) {
            log::warn!("acquire: sweep {} had no end marker", c.sweep);
            self.finish(SweepEnd::Reversal, SweepDirection::Unknown);
        }
        let taken_at = self.clock.now();
        let before = self.current.as_ref().map(|c| c.taken);
        self.estimate
            .taken(slot.sweep, slot.pushed_at, before.is_none());
        let lag = taken_at.saturating_duration_since(slot.pushed_at);
        if self.shedding
            && self
                .estimate
                .late(self.shared.max_latency.get(), lag, before.unwrap_or(0))
        {
            self.shed(slot);
            return;
        }
        self.take(slot);
        let cost = self.clock.now().saturating_duration_since(taken_at);
        self.estimate.frame_cost(cost);
    }

    /// Sheds the sweep of `slot` to keep within the latency bound: its
    /// queued frames are freed, later ones dropped at `push`, and the
    /// stacker is reset if the sweep was begun.
    fn shed(&mut self, slot: Slot) {
        let c = &self.shared.counters;
        let freed = self.shared.ring.shed(slot.sweep);
        add(&c.dropped_frames, 1 + freed as u64);
        add(&c.sweeps_dropped, 1);
        add(&c.shed_sweeps, 1);
        self.shared.ring.give_back(slot.frame);
        self.shed = Some(slot.sweep);
        if self.current.as_ref().is_some_and(|c| c.sweep == slot.sweep) {
            self.discard(false);
        }
    }

    /// Stacks the frame, or holds it back for a duplicate to replace.
    fn take(&mut self, slot: Slot) {
        let cur = self.current.get_or_insert(Current {
            sweep: slot.sweep,
            pending: None,
            first_at: slot.pushed_at,
            last_at: slot.pushed_at,
            taken: 0,
        });
        cur.last_at = cur.last_at.max(slot.pushed_at);
        cur.taken += 1;
        if !self.hold_back {
            // No frame can replace this one: stack it now.
            self.stack(slot);
            return;
        }
        let held = cur.pending.take();
        let next = match held {
            Some(mut p) if p.slot.plane == slot.plane => {
                let kept = *p
                    .sharpness
                    .get_or_insert_with(|| global_sharpness(p.slot.frame.view()));
                let new = global_sharpness(slot.frame.view());
                add(&self.shared.counters.duplicates_replaced, 1);
                if new > kept {
                    self.shared.ring.give_back(p.slot.frame);
                    Pending {
                        slot,
                        sharpness: Some(new),
                    }
                } else {
                    self.shared.ring.give_back(slot.frame);
                    p
                }
            }
            Some(p) => {
                self.stack(p.slot);
                Pending {
                    slot,
                    sharpness: None,
                }
            }
            None => Pending {
                slot,
                sharpness: None,
            },
        };
        if let Some(cur) = self.current.as_mut() {
            cur.pending = Some(next);
        }
    }

    /// Feeds one frame to the stacker and returns its buffer to the ring.
    fn stack(&mut self, slot: Slot) {
        let c = &self.shared.counters;
        let pushed = match &self.align_table {
            None => self.stacker.push(&slot.frame, slot.plane),
            Some(t) => self
                .stacker
                .push_warped(&slot.frame, slot.plane, t.tables(slot.plane)),
        };
        match pushed {
            Ok(()) => add(&c.frames_stacked, 1),
            Err(e) => {
                add(&c.discarded_frames, 1);
                self.shared.worker_error(e);
            }
        }
        self.shared.ring.give_back(slot.frame);
        self.done(Work::Frame);
    }

    fn take_spare(&mut self) -> Option<StackResult> {
        if let Some(r) = self.spare.take() {
            return Some(r);
        }
        match &self.sink {
            Sink::Channel { recycle, .. } => recycle.try_recv().ok(),
            Sink::Callback(_) => None,
        }
    }

    /// Finishes the stacker into a reused result when there is one.
    fn finish_stacker(&mut self) -> Option<StackResult> {
        let start = self.clock.now();
        // The first finish allocates the result: not a cost to expect.
        let first = std::mem::replace(&mut self.finished, true);
        let outcome = match self.take_spare() {
            Some(mut out) => self.stacker.finish_into(&mut out).map(|()| out),
            None => self.stacker.finish(),
        };
        self.done(Work::Finish);
        if !first {
            let cost = self.clock.now().saturating_duration_since(start);
            self.estimate.finish_cost(cost);
        }
        match outcome {
            Ok(out) => Some(out),
            Err(e) => {
                self.shared.worker_error(e);
                None
            }
        }
    }

    /// Stacks the frame held back, finishes the sweep and delivers it.
    fn finish(&mut self, end: SweepEnd, direction: SweepDirection) {
        let Some(mut cur) = self.current.take() else {
            return;
        };
        if let Some(p) = cur.pending.take() {
            self.stack(p.slot);
        }
        let planes = self.stacker.planes_pushed();
        if planes == 0 {
            return;
        }
        let keep = planes >= self.min_planes;
        let Some(result) = self.finish_stacker() else {
            return;
        };
        if !keep {
            add(&self.shared.counters.sweeps_discarded, 1);
            self.spare = Some(result);
            return;
        }
        let out = SweepResult {
            sweep: cur.sweep,
            direction,
            end,
            result,
            first_frame_at: cur.first_at,
            last_frame_at: cur.last_at,
            ready_at: self.clock.now(),
        };
        self.deliver(out);
    }

    fn deliver(&mut self, out: SweepResult) {
        let c = &self.shared.counters;
        add(&c.sweeps_out, 1);
        match &mut self.sink {
            Sink::Callback(f) => {
                f(&out);
                self.spare = Some(out.result);
            }
            Sink::Channel { tx, rx, .. } => {
                let mut out = out;
                // The worker holds a receiver, so the channel never
                // disconnects; when it is full the oldest result goes.
                while let Err(TrySendError::Full(back)) = tx.try_send(out) {
                    out = back;
                    if let Ok(old) = rx.try_recv() {
                        add(&c.results_dropped, 1);
                        self.spare = Some(old.result);
                    }
                }
            }
        }
    }

    /// Drops the sweep in progress: the frame held back is not stacked and
    /// the stacker is reset.
    fn discard(&mut self, closing: bool) {
        let Some(mut cur) = self.current.take() else {
            return;
        };
        let c = &self.shared.counters;
        if let Some(p) = cur.pending.take() {
            add(
                if closing {
                    &c.discarded_frames
                } else {
                    &c.dropped_frames
                },
                1,
            );
            self.shared.ring.give_back(p.slot.frame);
        }
        if closing {
            add(&c.sweeps_discarded, 1);
        }
        if self.stacker.planes_pushed() > 0 {
            // The stacker has no reset; finishing into a spare result is one.
            if let Some(r) = self.finish_stacker() {
                self.spare = Some(r);
            }
        }
    }
}
