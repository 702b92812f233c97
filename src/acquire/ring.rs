//! Strided camera buffers and the bounded ring between `push` and the worker.
//!
//! The ring is a fixed set of preallocated frames: `push` takes a free one,
//! copies the camera's rows into it and queues it; the worker feeds it to the
//! stacker and gives it back. Neither side allocates after start-up (the
//! queue's capacity is reserved up front), and the lock is held only to move
//! a frame between the free list and the queue, never during a copy.

use std::collections::VecDeque;
use std::sync::{Condvar, Mutex, MutexGuard};
use std::time::Instant;

use super::segment::{SweepDirection, SweepEnd};
use crate::error::{Error, Result};
use crate::frame::{Frame, FrameView, PixelFormat, PixelSlice, Pixels};

/// Bytes per pixel of a format in a camera buffer (Gray16: two bytes in the
/// machine's native byte order).
pub fn bytes_per_pixel(format: PixelFormat) -> usize {
    format.bytes_per_pixel()
}

/// A camera's frame, borrowed: rows of `width` pixels, `stride` bytes apart
/// (camera and frame-grabber buffers often pad their rows). Gray16 samples are
/// native-endian `u16`s; the slice needs no alignment.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StridedFrame<'a> {
    data: &'a [u8],
    width: u32,
    height: u32,
    stride: usize,
    format: PixelFormat,
}

impl<'a> StridedFrame<'a> {
    /// Checks that `data` holds `height` rows `stride` bytes apart (the last
    /// row may stop at its last pixel) and that a row fits in the stride.
    pub fn new(
        data: &'a [u8],
        width: u32,
        height: u32,
        stride: usize,
        format: PixelFormat,
    ) -> Result<Self> {
        if width == 0 || height == 0 {
            return Err(Error::ZeroSize { width, height });
        }
        let too_large = || Error::InvalidParameter(format!("frame {width}x{height} is too large"));
        let row = (width as usize)
            .checked_mul(bytes_per_pixel(format))
            .ok_or_else(too_large)?;
        if stride < row {
            return Err(Error::InvalidParameter(format!(
                "row stride {stride} bytes is shorter than a row of {width} {format:?} pixels ({row} bytes)"
            )));
        }
        let want = stride
            .checked_mul(height as usize - 1)
            .and_then(|n| n.checked_add(row))
            .ok_or_else(too_large)?;
        if data.len() < want {
            return Err(Error::BufferLength {
                want,
                got: data.len(),
            });
        }
        Ok(StridedFrame {
            data,
            width,
            height,
            stride,
            format,
        })
    }

    /// A tightly packed buffer (stride = one row).
    pub fn packed(data: &'a [u8], width: u32, height: u32, format: PixelFormat) -> Result<Self> {
        Self::new(
            data,
            width,
            height,
            width as usize * bytes_per_pixel(format),
            format,
        )
    }

    pub fn width(&self) -> u32 {
        self.width
    }
    pub fn height(&self) -> u32 {
        self.height
    }
    pub fn format(&self) -> PixelFormat {
        self.format
    }
    /// Bytes from one row to the next.
    pub fn stride(&self) -> usize {
        self.stride
    }

    fn row_bytes(&self) -> usize {
        self.width as usize * bytes_per_pixel(self.format)
    }

    /// Copies the pixels into `frame`, which must have the same size and
    /// format. Row by row when padded, in one go when packed.
    pub fn copy_into(&self, frame: &mut Frame) -> Result<()> {
        if frame.width() != self.width || frame.height() != self.height {
            return Err(Error::SizeMismatch {
                want_w: frame.width(),
                want_h: frame.height(),
                got_w: self.width,
                got_h: self.height,
            });
        }
        if frame.format() != self.format {
            return Err(Error::FormatMismatch {
                want: frame.format(),
                got: self.format,
            });
        }
        let dst: &mut [u8] = match frame.pixels_mut() {
            Pixels::Gray8(v) | Pixels::Rgb8(v) => v,
            Pixels::Gray16(v) => bytemuck::cast_slice_mut(v),
        };
        let row = self.row_bytes();
        if self.stride == row {
            dst.copy_from_slice(&self.data[..dst.len()]);
        } else {
            for (y, out) in dst.chunks_exact_mut(row).enumerate() {
                let start = y * self.stride;
                out.copy_from_slice(&self.data[start..start + row]);
            }
        }
        Ok(())
    }
}

impl<'a> From<FrameView<'a>> for StridedFrame<'a> {
    fn from(v: FrameView<'a>) -> Self {
        let data: &'a [u8] = match v.pixels() {
            PixelSlice::Gray8(s) | PixelSlice::Rgb8(s) => s,
            PixelSlice::Gray16(s) => bytemuck::cast_slice(s),
        };
        StridedFrame {
            data,
            width: v.width(),
            height: v.height(),
            stride: v.width() as usize * bytes_per_pixel(v.format()),
            format: v.format(),
        }
    }
}

impl<'a> From<&'a Frame> for StridedFrame<'a> {
    fn from(f: &'a Frame) -> Self {
        f.view().into()
    }
}

/// A queued frame and what the segmenter said about it.
#[derive(Debug)]
pub(crate) struct Slot {
    pub frame: Frame,
    pub sweep: u64,
    pub plane: usize,
    /// When `push` was called for it.
    pub pushed_at: Instant,
}

/// What flows from `push` to the worker, in order.
#[derive(Debug)]
pub(crate) enum Item {
    Frame(Slot),
    /// Sweep `sweep` has no more frames: finish it.
    End {
        sweep: u64,
        end: SweepEnd,
        direction: SweepDirection,
    },
    /// Discard sweep `sweep`, which the worker has started: back-pressure
    /// dropped the rest of it, or the pipeline is closing
    /// ([`super::OnClose::Discard`]).
    Discard {
        sweep: u64,
        closing: bool,
    },
}

#[derive(Debug)]
pub(crate) struct RingState {
    pub free: Vec<Frame>,
    pub queue: VecDeque<Item>,
    /// Frames (not control items) in `queue`.
    pub queued_frames: usize,
    /// The sweep the worker has frames of, if any.
    pub worker_sweep: Option<u64>,
    /// No more items will come; the worker drains the queue and stops.
    pub closing: bool,
    /// False once the worker thread has ended (even by a panic).
    pub worker_alive: bool,
    /// The worker is waiting for an item (only then is it woken).
    pub worker_waiting: bool,
    /// `push` is waiting for a free frame ([`super::BackPressure::Block`]).
    pub producer_waiting: bool,
    /// The sweep the worker shed to keep within the latency bound: `push`
    /// drops the rest of its frames.
    pub shed: Option<u64>,
}

/// The ring: its state behind one lock, and two condition variables.
#[derive(Debug)]
pub(crate) struct Ring {
    state: Mutex<RingState>,
    /// Signalled when an item is queued or closing is set.
    pub work: Condvar,
    /// Signalled when a frame returns to the free list or the worker ends.
    pub space: Condvar,
}

/// Writes every page of a frame's buffer once. A fresh allocation this large
/// is mapped lazily, zero page by zero page: the first `push` into each ring
/// frame would take its page faults (64 for a 512² Gray8 frame, ~100 µs), at
/// the start of acquisition and whenever the ring fills deeper than before.
fn prefault(frame: &mut Frame) {
    // `black_box`: the buffer is known to be zero, and a fill with zeros
    // could otherwise be left out.
    match std::hint::black_box(frame.pixels_mut()) {
        Pixels::Gray8(v) | Pixels::Rgb8(v) => v.fill(0),
        Pixels::Gray16(v) => v.fill(0),
    }
}

impl Ring {
    /// `frames` preallocated frames of the given size and format, their
    /// memory already mapped.
    pub fn new(frames: usize, width: u32, height: u32, format: PixelFormat) -> Result<Self> {
        let free = (0..frames)
            .map(|_| {
                let mut frame = Frame::zeros(width, height, format)?;
                prefault(&mut frame);
                Ok(frame)
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Ring {
            state: Mutex::new(RingState {
                free,
                // Frames, plus at most one End per sweep with frames queued
                // and one Discard: 2·frames + 4 never fills.
                queue: VecDeque::with_capacity(2 * frames + 4),
                queued_frames: 0,
                worker_sweep: None,
                closing: false,
                worker_alive: true,
                worker_waiting: false,
                producer_waiting: false,
                shed: None,
            }),
            work: Condvar::new(),
            space: Condvar::new(),
        })
    }

    /// Locks the state; a panic elsewhere while it was held does not make it
    /// unusable (every update leaves it consistent).
    pub fn lock(&self) -> MutexGuard<'_, RingState> {
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Waits until the worker gives a frame back (or ends).
    pub fn wait_space<'a>(&self, mut g: MutexGuard<'a, RingState>) -> MutexGuard<'a, RingState> {
        g.producer_waiting = true;
        let mut g = self.space.wait(g).unwrap_or_else(|e| e.into_inner());
        g.producer_waiting = false;
        g
    }

    /// Queues items and wakes the worker if it waits; returns the number of
    /// frames now queued.
    pub fn enqueue(&self, items: impl IntoIterator<Item = Item>) -> usize {
        self.enqueue_locked(self.lock(), items)
    }

    fn enqueue_locked(
        &self,
        mut st: MutexGuard<'_, RingState>,
        items: impl IntoIterator<Item = Item>,
    ) -> usize {
        for item in items {
            if matches!(item, Item::Frame(_)) {
                st.queued_frames += 1;
            }
            st.queue.push_back(item);
        }
        let (queued, wake) = (st.queued_frames, st.worker_waiting);
        drop(st);
        if wake {
            self.work.notify_one();
        }
        queued
    }

    /// Queues a frame as [`Ring::enqueue`] does, unless the worker shed its
    /// sweep while it was being copied: then the frame goes back to the free
    /// list and `None` is returned.
    pub fn enqueue_frame(&self, slot: Slot) -> Option<usize> {
        let mut st = self.lock();
        if st.shed == Some(slot.sweep) {
            st.free.push(slot.frame);
            return None;
        }
        Some(self.enqueue_locked(st, [Item::Frame(slot)]))
    }

    /// Sheds `sweep` (the latency bound): its queued frames go back to the
    /// free list and later ones are dropped at `push`. Returns how many
    /// frames were freed.
    pub fn shed(&self, sweep: u64) -> usize {
        let mut st = self.lock();
        let freed = st.remove_sweep(sweep);
        st.shed = Some(sweep);
        if st.worker_sweep == Some(sweep) {
            st.worker_sweep = None;
        }
        let wake = st.producer_waiting && freed > 0;
        drop(st);
        if wake {
            self.space.notify_one();
        }
        freed
    }

    /// The worker's next item, waiting for one; `None` once closing and
    /// drained. `idle` runs once, without the lock, if the queue is found
    /// empty (before waiting, or before `None`).
    pub fn next(&self, idle: impl FnOnce()) -> Option<Item> {
        let mut st = self.lock();
        let mut idle = Some(idle);
        loop {
            if let Some(item) = st.queue.pop_front() {
                match &item {
                    Item::Frame(s) => {
                        st.queued_frames -= 1;
                        st.worker_sweep = Some(s.sweep);
                    }
                    Item::End { sweep, .. } | Item::Discard { sweep, .. } => {
                        if st.worker_sweep == Some(*sweep) {
                            st.worker_sweep = None;
                        }
                    }
                }
                return Some(item);
            }
            if let Some(idle) = idle.take() {
                drop(st);
                idle();
                st = self.lock();
                continue;
            }
            if st.closing {
                return None;
            }
            st.worker_waiting = true;
            st = self.work.wait(st).unwrap_or_else(|e| e.into_inner());
            st.worker_waiting = false;
        }
    }

    /// Returns a frame to the free list.
    pub fn give_back(&self, frame: Frame) {
        let mut st = self.lock();
        st.free.push(frame);
        let wake = st.producer_waiting;
        drop(st);
        if wake {
            self.space.notify_one();
        }
    }
}

impl RingState {
    /// [`super::BackPressure::DropOldestSweep`]: takes every queued frame of
    /// the oldest sweep in the queue (and its End) back into the free list,
    /// preserving the order of the rest, and queues a Discard in front when
    /// the worker had started that sweep. Returns the sweep and how many
    /// frames were dropped, or `None` when no frame is queued.
    pub fn drop_oldest_sweep(&mut self) -> Option<(u64, usize)> {
        let oldest = self.queue.iter().find_map(|item| match item {
            Item::Frame(s) => Some(s.sweep),
            _ => None,
        })?;
        let dropped = self.remove_sweep(oldest);
        if self.worker_sweep == Some(oldest) {
            self.queue.push_front(Item::Discard {
                sweep: oldest,
                closing: false,
            });
        }
        Some((oldest, dropped))
    }

    /// Takes every queued frame of `sweep` (and its End) back into the free
    /// list, preserving the order of the rest; returns how many frames.
    fn remove_sweep(&mut self, sweep: u64) -> usize {
        let mut removed = 0;
        for _ in 0..self.queue.len() {
            let Some(item) = self.queue.pop_front() else {
                break;
            };
            match item {
                Item::Frame(s) if s.sweep == sweep => {
                    self.free.push(s.frame);
                    removed += 1;
                }
                Item::End { sweep: s, .. } if s == sweep => {}
                other => self.queue.push_back(other),
            }
        }
        self.queued_frames -= removed;
        removed
    }
}
