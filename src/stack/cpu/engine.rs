//! The threaded engine: two batches of frames, the bands, the jobs on the
//! pool.

use super::band::Band;
use super::frames_per_batch;
use super::kernel::{Geometry, BLOCK};
use super::lane::{Lane, Sample};
use super::output::{Outputs, Pix};
use crate::focus::{measure_map, FocusMeasure, FocusParams};
use crate::frame::{FrameView, PixelFormat};
use crate::pool::lock;
use crate::simd::{simd_level, Simd};
use crate::stack::{height_recip, Cover, Neighbour, StackConfig, SweepParams};
use crossbeam_channel::{Receiver, Sender};
use rayon::prelude::*;
use std::any::Any;
use std::panic::{catch_unwind, resume_unwind, AssertUnwindSafe};
use std::sync::{Arc, Mutex};

/// One frame of the batch: its plane, how it neighbours the previous push,
/// its focus samples as edge-padded rows (`pw` wide) and, for RGB, its packed
/// pixels (`wp` wide).
pub(super) struct Slot<S> {
    pub(super) plane: u32,
    pub(super) nb: Neighbour,
    pub(super) samples: Vec<S>,
    pub(super) rgb: Vec<u32>,
    /// The focus value of every pixel, for measures other than IQM (`w` wide).
    pub(super) map: Vec<u32>,
    /// The frame's [`Cover`]: empty, or one span per image row.
    pub(super) cover: Vec<[u32; 2]>,
}

/// All bands and the two batches of one lane/sample/pixel combination.
///
/// A full batch is processed asynchronously: [`Engine::flush`] moves the
/// bands and the batch's slots into a job on the rayon pool and returns, and
/// the caller copies the next frames into the other set of slots meanwhile.
/// The copy (grey frames are copied on the calling thread) is then no longer
/// serial with the processing, which would leave the pool idle during every
/// copy. When the next batch is full while the job still runs, it is handed
/// to that job ([`Handoff`]), which goes on with it as soon as it is done with
/// its own and gives the caller the slots it has finished with: the pool does
/// not wait for the caller's thread to wake up and start a job at every batch
/// (which idled both cores of the 2-core VM at every batch: the hand-over made
/// the 512², a = 2 sweep 4–9 % faster, a fifth fewer context switches). One job
/// at a time holds the bands and processes the batches in push order, and
/// whatever needs the bands ([`Engine::finish`], drop) waits for it first:
/// the results do not change.
pub(super) struct Engine<L: Lane, S: Sample, P: Pix> {
    pub(super) g: Geometry,
    pub(super) measure: FocusMeasure,
    pub(super) focus: FocusParams,
    /// Empty while a job holds them.
    pub(super) bands: Vec<Band<L, P>>,
    /// The batch being filled.
    pub(super) slots: Vec<Slot<S>>,
    /// The other batch; empty while a job holds it.
    pub(super) spare: Vec<Slot<S>>,
    pub(super) filled: usize,
    pub(super) simd: Simd,
    /// Whether a job holds the bands and the spare batch.
    pub(super) in_flight: bool,
    /// The batch handed to the job in flight, if it still runs.
    pub(super) handoff: Arc<Mutex<Handoff<S>>>,
    /// A job hands back finished batches and, when it ends, the bands.
    pub(super) done_tx: Sender<Done<L, S, P>>,
    pub(super) done_rx: Receiver<Done<L, S, P>>,
}

/// A full batch waiting for the running job, and whether a job runs: the job
/// reads both under the lock before it ends, so a batch put here while
/// `running` is always picked up.
pub(super) struct Handoff<S> {
    pub(super) running: bool,
    pub(super) next: Option<(Vec<Slot<S>>, usize)>,
}

/// What a job hands back.
pub(super) enum Done<L: Lane, S: Sample, P: Pix> {
    /// It went on with the handed-over batch: the slots it finished with.
    Taken(Vec<Slot<S>>),
    /// It ended: the bands, its last batch, a handed-over batch it did not
    /// process (only after a panic), and its panic if it had one.
    Ended {
        bands: Vec<Band<L, P>>,
        slots: Vec<Slot<S>>,
        unprocessed: Option<Vec<Slot<S>>>,
        panic: Option<Box<dyn Any + Send>>,
    },
}

/// Rows per band: enough bands to balance the threads, few enough halo rows.
pub(super) fn band_rows(h: usize) -> usize {
    let threads = rayon::current_num_threads().max(1);
    h.div_ceil(4 * threads).clamp(16, 128).min(h)
}

impl<L: Lane, S: Sample, P: Pix> Engine<L, S, P> {
    pub(super) fn new(c: &StackConfig) -> Self {
        let w = c.width as usize;
        let g = Geometry {
            w,
            h: c.height as usize,
            r: c.focus.dispersion_radius as usize,
            a: c.focus.area_radius as usize,
            wp: w.div_ceil(BLOCK) * BLOCK,
        };
        let rows = band_rows(g.h);
        let bands = (0..g.h)
            .step_by(rows)
            .map(|y0| Band::new(g, y0, (y0 + rows).min(g.h)))
            .collect();
        let rgb = if c.format == PixelFormat::Rgb8 {
            g.wp * g.h
        } else {
            0
        };
        let map = if c.measure == FocusMeasure::Iqm {
            0
        } else {
            g.w * g.h
        };
        let slot_bytes = g.pw() * g.h * std::mem::size_of::<S>() + (rgb + map) * 4;
        let per_batch = frames_per_batch(slot_bytes);
        let batch = || {
            (0..per_batch)
                .map(|_| Slot {
                    plane: 0,
                    nb: Neighbour::None,
                    samples: vec![S::default(); g.pw() * g.h],
                    rgb: vec![0; rgb],
                    map: Vec::new(),
                    cover: Vec::new(),
                })
                .collect()
        };
        // One job at a time, which sends at most one `Taken` the caller has
        // not received yet and then `Ended`: a send never blocks.
        let (done_tx, done_rx) = crossbeam_channel::bounded(2);
        Engine {
            g,
            measure: c.measure,
            focus: c.focus,
            bands,
            slots: batch(),
            spare: batch(),
            filled: 0,
            simd: simd_level(),
            in_flight: false,
            handoff: Arc::new(Mutex::new(Handoff {
                running: false,
                next: None,
            })),
            done_tx,
            done_rx,
        }
    }

    /// Copies a frame into the next batch slot; `fill(samples_row, rgb_row, y)`
    /// writes image row y (`w` samples, and `w` packed pixels for RGB).
    /// Hands the batch to the pool when it is full ([`Engine::flush`]).
    pub(super) fn push_with<F>(
        &mut self,
        frame: &FrameView<'_>,
        plane: u32,
        nb: Neighbour,
        cover: &Cover,
        fill: F,
    ) where
        F: Fn(&mut [S], &mut [u32], usize) + Sync,
    {
        let g = self.g;
        let slot = &mut self.slots[self.filled];
        slot.plane = plane;
        slot.nb = nb;
        slot.cover.clear();
        slot.cover.extend_from_slice(cover);
        if self.measure != FocusMeasure::Iqm {
            measure_map(frame, self.measure, &self.focus, &mut slot.map);
        }
        let pad = |row: &mut [S]| {
            let (first, last) = (row[g.r], row[g.r + g.w - 1]);
            row[..g.r].iter_mut().for_each(|v| *v = first);
            row[g.r + g.w..].iter_mut().for_each(|v| *v = last);
        };
        if slot.rgb.is_empty() {
            // A grey copy is memory-bound: on this thread (while the pool
            // processes the previous batch), with no hand-over to the pool
            // and back for every frame.
            for (y, row) in slot.samples.chunks_mut(g.pw()).enumerate() {
                fill(&mut row[g.r..g.r + g.w], &mut [], y);
            }
            // Padded in a pass of its own: reading a row's ends right after
            // its copy waited for the copy's stores (90 % of the push).
            slot.samples.chunks_mut(g.pw()).for_each(pad);
        } else {
            // Luma is worth spreading over the threads.
            slot.samples
                .par_chunks_mut(g.pw())
                .zip(slot.rgb.par_chunks_mut(g.wp))
                .enumerate()
                .with_min_len(32)
                .for_each(|(y, (row, rgb))| {
                    fill(&mut row[g.r..g.r + g.w], &mut rgb[..g.w], y);
                    pad(row);
                });
        }
        self.filled += 1;
        if self.filled == self.slots.len() {
            self.flush();
        }
    }

    /// Starts processing the frames waiting in the batch: hands it to the
    /// job in flight if that still runs (and waits for the batch it is done
    /// with), or else waits for the job to end and hands the bands and the
    /// batch to a new one on the pool; then goes on with the other batch. (A
    /// job's panic resumes here; the batch is then dropped with the sweep.)
    pub(super) fn flush(&mut self) {
        if self.filled == 0 {
            return;
        }
        let n = self.filled;
        self.filled = 0;
        if self.in_flight {
            let mut handoff = lock(&self.handoff);
            if handoff.running {
                // The job goes on with this batch and hands back the one it
                // finishes: refill that.
                handoff.next = Some((std::mem::take(&mut self.slots), n));
                drop(handoff);
                #[cfg(test)]
                super::tests::HANDOFFS.with(|c| c.set(c.get() + 1));
                match self.recv() {
                    Done::Taken(slots) => self.slots = slots,
                    ended => {
                        let panic = self.ended(ended);
                        resume_unwind(panic.expect("a job ends early only on a panic"));
                    }
                }
                return;
            }
            drop(handoff);
            self.wait();
        }
        let (g, simd) = (self.g, self.simd);
        let mut bands = std::mem::take(&mut self.bands);
        let slots = std::mem::replace(&mut self.slots, std::mem::take(&mut self.spare));
        let (done, handoff) = (self.done_tx.clone(), Arc::clone(&self.handoff));
        lock(&handoff).running = true;
        rayon::spawn(move || {
            let (mut slots, mut n) = (slots, n);
            loop {
                // A panic goes back to the engine's thread, as it would from
                // `par_iter_mut` there (rayon would abort the process).
                let panic = catch_unwind(AssertUnwindSafe(|| {
                    #[cfg(test)]
                    super::tests::injected_fault();
                    bands
                        .par_iter_mut()
                        .for_each(|b| b.process_dispatch(simd, g, &slots[..n]))
                }))
                .err();
                let mut h = lock(&handoff);
                match h.next.take() {
                    Some((next, next_n)) if panic.is_none() => {
                        drop(h);
                        // Fails only once the engine is gone; the job then
                        // drops all.
                        let _ = done.send(Done::Taken(std::mem::replace(&mut slots, next)));
                        n = next_n;
                    }
                    unprocessed => {
                        h.running = false;
                        drop(h);
                        let _ = done.send(Done::Ended {
                            bands,
                            slots,
                            unprocessed: unprocessed.map(|(slots, _)| slots),
                            panic,
                        });
                        return;
                    }
                }
            }
        });
        self.in_flight = true;
    }

    /// Waits for the job in flight, if any, and takes the bands and its batch
    /// back; a panic in the job resumes here.
    pub(super) fn wait(&mut self) {
        if let Some(panic) = self.join() {
            resume_unwind(panic);
        }
    }

    /// [`Engine::wait`], returning the job's panic instead of resuming it.
    pub(super) fn join(&mut self) -> Option<Box<dyn Any + Send>> {
        if !self.in_flight {
            return None;
        }
        let done = self.recv();
        self.ended(done)
    }

    /// The job's next message; on a pool thread it helps the pool meanwhile
    /// ([`crate::pool::recv_helping_pool`]).
    pub(super) fn recv(&self) -> Done<L, S, P> {
        crate::pool::recv_helping_pool(&self.done_rx)
            .expect("the engine holds a sender, and a job always sends")
    }

    /// Takes back what an ended job returns; its panic, if it had one.
    pub(super) fn ended(&mut self, done: Done<L, S, P>) -> Option<Box<dyn Any + Send>> {
        // `flush` receives every `Taken` right after its hand-over, so the
        // next message of a job is `Ended`.
        let Done::Ended {
            bands,
            slots,
            unprocessed,
            panic,
        } = done
        else {
            unreachable!("a batch handed over is taken back by flush")
        };
        self.in_flight = false;
        self.bands = bands;
        self.spare = slots;
        if let Some(slots) = unprocessed {
            self.slots = slots;
        }
        panic
    }

    /// Flushes the batch, finalises every pixel into `out` and resets the state.
    pub(super) fn finish(&mut self, p: &SweepParams, out: &mut Outputs<P>) {
        self.flush();
        self.wait();
        let w = self.g.w;
        out.resize(w * self.g.h);
        // Split every output by band rows, then fill the bands in parallel.
        let mut parts = Vec::with_capacity(self.bands.len());
        {
            let mut rest = out.split();
            for b in &self.bands {
                let (head, tail) = rest.split_at((b.y1 - b.y0) * w);
                parts.push(head);
                rest = tail;
            }
        }
        let (g, simd) = (self.g, self.simd);
        let recip = height_recip(p.planes);
        self.bands.par_iter_mut().zip(parts).for_each(|(b, mut o)| {
            b.ensure_state(g); // a sweep without frames
            b.finalize_dispatch(simd, g, p, recip, &mut o);
            b.reset();
        });
    }
}

impl<L: Lane, S: Sample, P: Pix> Drop for Engine<L, S, P> {
    /// Waits for the job in flight, so that a dropped engine leaves no work
    /// or memory behind; its panic, if any, is dropped with it.
    fn drop(&mut self) {
        let _ = self.join();
    }
}
