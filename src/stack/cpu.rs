//! The CPU backend: the same integer algorithm as the shaders, written to be
//! fast.
//!
//! - Frames are copied into a small batch (edge-padded rows, luma for RGB) and
//!   processed [`BATCH`] at a time, so each row of the sweep state is loaded
//!   once per batch and updated in L1 for every frame of it. A full batch is
//!   processed on the pool while the caller copies the next frames into a
//!   second one; memory is bounded by the two batches, never by N.
//! - A batch is processed in row bands in parallel (rayon). Within a band, D
//!   (paper A Eq. 1, inner sums) is computed row by row in register blocks that
//!   autovectorise, the (2a+1)² area sum is separable (a running vertical sum
//!   over a ring of D rows, then a direct horizontal sum).
//! - The running max-focus selection is branch-free over the best value and
//!   its plane ("greater, or equal on a lower plane" wins), all in one lane
//!   width and on local copies of the state block, which is what lets LLVM
//!   vectorise it as one loop; only the AIF blend has a loop of its own.
//!
//! Lanes are u16 whenever the largest possible IQM fits (8-bit input with the
//! paper's radii), u32 otherwise; the state is O(1) per pixel.

// Block loops index several fixed-size arrays by the same lane `i`, as the
// shaders do; that form is what LLVM turns into vector code.
#![allow(clippy::needless_range_loop)]

#[cfg(test)]
use std::cell::Cell;

#[cfg(target_arch = "x86_64")]
mod avx512;
mod band;
mod engine;
mod finalize;
mod kernel;
mod lane;
mod output;
mod select;

use engine::Engine;
use kernel::BLOCK;
use lane::{Lane, Sample};
use output::{Outputs, Pix};

use super::{Cover, Neighbour, StackConfig, StackResult, SweepEngine, SweepParams};
use crate::error::Result;
use crate::focus::FocusMeasure;
use crate::frame::{luma, Frame, FrameView, PixelFormat, PixelSlice};
use crate::simd::Simd;

/// Frames processed together at most; the engine holds two batches of
/// frames (one being filled, one being processed), which bounds its frame
/// memory. (10, which divides every N = 30·FRAME, measured +3 % at 512² and
/// 4–31 % slower at 1024².)
pub const BATCH: usize = 8;

/// The bytes the two batches' frame copies may take: large frames come in
/// smaller batches (at least one frame each). 2048² grey keeps whole
/// batches; a 3-megapixel RGB frame (16 MB copied: luma and packed pixels)
/// comes two at a time, 63 rather than 250 MB.
const BATCHES_BYTES: usize = 72 << 20;

/// Frames per batch for copies of `slot_bytes` each.
fn frames_per_batch(slot_bytes: usize) -> usize {
    #[cfg(test)]
    let budget = tests::BATCHES_BYTES_SET
        .with(Cell::get)
        .unwrap_or(BATCHES_BYTES);
    #[cfg(not(test))]
    let budget = BATCHES_BYTES;
    (budget / 2 / slot_bytes.max(1)).clamp(1, BATCH)
}

enum Inner {
    Gray8Narrow(Engine<u16, u8, u8>),
    Gray8Wide(Engine<u32, u8, u8>),
    Gray16(Engine<u32, u16, u16>),
    Rgb8Narrow(Engine<u16, u8, u32>),
    Rgb8Wide(Engine<u32, u8, u32>),
}

/// The CPU sweep engine.
pub struct CpuStacker {
    params: SweepParams,
    config: StackConfig,
    inner: Inner,
}

impl CpuStacker {
    pub fn new(config: &StackConfig) -> Self {
        let narrow = config.measure == FocusMeasure::Iqm
            && config.focus.max_iqm(config.format.max_value()) < u16::MAX as u64;
        let inner = match (config.format, narrow) {
            (PixelFormat::Gray8, true) => Inner::Gray8Narrow(Engine::new(config)),
            (PixelFormat::Gray8, false) => Inner::Gray8Wide(Engine::new(config)),
            (PixelFormat::Gray16, _) => Inner::Gray16(Engine::new(config)),
            (PixelFormat::Rgb8, true) => Inner::Rgb8Narrow(Engine::new(config)),
            (PixelFormat::Rgb8, false) => Inner::Rgb8Wide(Engine::new(config)),
        };
        CpuStacker {
            params: config.sweep_params(),
            config: *config,
            inner,
        }
    }
}

fn copy_gray<T: Copy + Sync>(
    data: &[T],
    w: usize,
) -> impl Fn(&mut [T], &mut [u32], usize) + Sync + '_ {
    move |row, _, y| row.copy_from_slice(&data[y * w..(y + 1) * w])
}

fn copy_rgb(
    data: &[u8],
    w: usize,
    simd: Simd,
) -> impl Fn(&mut [u8], &mut [u32], usize) + Sync + '_ {
    move |row, rgb, y| {
        let src = &data[3 * y * w..3 * (y + 1) * w];
        simd.run(|| rgb_row(src, row, rgb))
    }
}

/// One RGB row's luma and packed pixels, run through [`Simd::run`]: in the
/// baseline's SSE2 the stride-3 loads stayed scalar and took half of an Rgb8
/// sweep.
#[inline(always)]
fn rgb_row(src: &[u8], row: &mut [u8], rgb: &mut [u32]) {
    for ((l, p), px) in row.iter_mut().zip(rgb.iter_mut()).zip(src.chunks_exact(3)) {
        *l = luma(px[0], px[1], px[2]);
        *p = px[0] as u32 | (px[1] as u32) << 8 | (px[2] as u32) << 16;
    }
}

impl SweepEngine for CpuStacker {
    fn flush(&mut self) {
        match &mut self.inner {
            Inner::Gray8Narrow(e) => e.flush(),
            Inner::Gray8Wide(e) => e.flush(),
            Inner::Gray16(e) => e.flush(),
            Inner::Rgb8Narrow(e) => e.flush(),
            Inner::Rgb8Wide(e) => e.flush(),
        }
    }

    fn push_covered(
        &mut self,
        frame: FrameView<'_>,
        plane: u32,
        nb: Neighbour,
        cover: &Cover,
    ) -> Result<()> {
        let w = self.config.width as usize;
        match (&mut self.inner, frame.pixels()) {
            (Inner::Gray8Narrow(e), PixelSlice::Gray8(s)) => {
                e.push_with(&frame, plane, nb, cover, copy_gray(s, w))
            }
            (Inner::Gray8Wide(e), PixelSlice::Gray8(s)) => {
                e.push_with(&frame, plane, nb, cover, copy_gray(s, w))
            }
            (Inner::Gray16(e), PixelSlice::Gray16(s)) => {
                e.push_with(&frame, plane, nb, cover, copy_gray(s, w))
            }
            (Inner::Rgb8Narrow(e), PixelSlice::Rgb8(s)) => {
                e.push_with(&frame, plane, nb, cover, copy_rgb(s, w, e.simd))
            }
            (Inner::Rgb8Wide(e), PixelSlice::Rgb8(s)) => {
                e.push_with(&frame, plane, nb, cover, copy_rgb(s, w, e.simd))
            }
            _ => {
                return Err(crate::error::Error::FormatMismatch {
                    want: self.config.format,
                    got: frame.format(),
                })
            }
        }
        Ok(())
    }

    fn finish(&mut self, planes_pushed: u32) -> Result<StackResult> {
        let p = &self.params;
        let mut out = StackResult {
            width: p.width,
            height: p.height,
            planes: p.planes,
            swing_um: self.config.swing_um,
            planes_pushed,
            aif: Frame::zeros(p.width, p.height, self.config.format)?,
            index: Vec::new(),
            height_map: Vec::new(),
            peak: Vec::new(),
            depth_um: Vec::new(),
            confidence: Vec::new(),
            depth_regularized_um: Vec::new(),
            trusted: Vec::new(),
        };
        self.finish_into(planes_pushed, &mut out)?;
        Ok(out)
    }

    fn finish_into(&mut self, planes_pushed: u32, out: &mut StackResult) -> Result<()> {
        let p = self.params;
        match &mut self.inner {
            Inner::Gray8Narrow(e) => finish_engine(e, &p, out)?,
            Inner::Gray8Wide(e) => finish_engine(e, &p, out)?,
            Inner::Gray16(e) => finish_engine(e, &p, out)?,
            Inner::Rgb8Narrow(e) => finish_engine(e, &p, out)?,
            Inner::Rgb8Wide(e) => finish_engine(e, &p, out)?,
        }
        out.width = p.width;
        out.height = p.height;
        out.planes = p.planes;
        out.swing_um = self.config.swing_um;
        out.planes_pushed = planes_pushed;
        Ok(())
    }
}

/// Finishes `e` into `out`, reusing `out`'s buffers.
fn finish_engine<L: Lane, S: Sample, P: Pix>(
    e: &mut Engine<L, S, P>,
    p: &SweepParams,
    out: &mut StackResult,
) -> Result<()> {
    let mut o = Outputs {
        index: std::mem::take(&mut out.index),
        height: std::mem::take(&mut out.height_map),
        peak: std::mem::take(&mut out.peak),
        depth: std::mem::take(&mut out.depth_um),
        confidence: std::mem::take(&mut out.confidence),
        aif: P::take(out.aif.pixels_mut()),
    };
    e.finish(p, &mut o);
    out.aif = Frame::new(p.width, p.height, P::into_pixels(o.aif))?;
    out.index = o.index;
    out.height_map = o.height;
    out.peak = o.peak;
    out.depth_um = o.depth;
    out.confidence = o.confidence;
    Ok(())
}

#[cfg(test)]
mod tests {
    use std::cell::Cell;
    use std::panic::{catch_unwind, AssertUnwindSafe};

    use super::{frames_per_batch, BATCH, BLOCK};
    use crate::frame::{Frame, PixelFormat, Pixels};
    use crate::stack::{assert_same, reference::stack_reference, Backend, StackConfig, Stacker};

    thread_local! {
        /// Batches this thread handed to a running job.
        pub(super) static HANDOFFS: Cell<usize> = const { Cell::new(0) };
        /// Replaces [`super::BATCHES_BYTES`] for engines made on this thread.
        pub(super) static BATCHES_BYTES_SET: Cell<Option<usize>> = const { Cell::new(None) };
        /// Jobs' batches on this thread until an injected panic; `None`: none.
        static FAULT_IN: Cell<Option<usize>> = const { Cell::new(None) };
    }

    /// Panics in a job's batch when [`FAULT_IN`] counts down to zero.
    pub(super) fn injected_fault() {
        FAULT_IN.with(|f| match f.get() {
            Some(0) => {
                f.set(None);
                panic!("injected fault");
            }
            Some(k) => f.set(Some(k - 1)),
            None => {}
        });
    }

    fn noise(w: u32, h: u32, n: usize) -> Vec<Frame> {
        let mut st = 0x9e37_79b9_7f4a_7c15u64;
        (0..n)
            .map(|_| {
                let v = (0..w * h)
                    .map(|_| {
                        st = st
                            .wrapping_mul(6364136223846793005)
                            .wrapping_add(1442695040888963407);
                        (st >> 56) as u8
                    })
                    .collect();
                Frame::gray8(w, h, v).unwrap()
            })
            .collect()
    }

    fn one_thread() -> rayon::ThreadPool {
        rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap()
    }

    #[test]
    fn batches_handed_to_the_running_job_give_the_reference() {
        // On a pool of one, the caller runs on the pool's thread: the job
        // spawned by a flush cannot start before the caller waits, so the
        // next flush finds it running and hands its batch over. With 3·BATCH + 5
        // frames: flush 1 starts a job, flush 2 hands over (and its wait
        // runs the job through both batches), flush 3 starts a new job, and
        // the partial flush of `finish` hands over again.
        let (w, h, n) = (45u32, 23u32, 3 * BATCH + 5);
        let frames = noise(w, h, n);
        for a in [2, 7] {
            let mut cfg = StackConfig::new(w, h, PixelFormat::Gray8, n);
            cfg.focus.area_radius = a;
            let views: Vec<_> = frames.iter().map(|f| f.view()).collect();
            let want = stack_reference(&cfg, &views).unwrap();
            let (got, handoffs) = one_thread().install(|| {
                let before = HANDOFFS.with(Cell::get);
                let mut s = Stacker::new(cfg, Backend::Cpu).unwrap();
                for (k, f) in frames.iter().enumerate() {
                    s.push(f, k).unwrap();
                }
                (s.finish().unwrap(), HANDOFFS.with(Cell::get) - before)
            });
            assert_eq!(handoffs, 2, "a = {a}");
            assert_same(&got, &want, &format!("a = {a}"));
        }
    }

    #[test]
    fn batches_cut_to_the_memory_budget_give_the_reference() {
        let (w, h, n) = (37u32, 19u32, 13usize);
        let gray = noise(w, h, n);
        let rgb: Vec<Frame> = gray
            .iter()
            .map(|f| {
                let Pixels::Gray8(v) = f.pixels() else {
                    unreachable!()
                };
                let px = v.iter().flat_map(|&g| [g, g.wrapping_mul(3), !g]).collect();
                Frame::rgb8(w, h, px).unwrap()
            })
            .collect();
        for frames in [&gray, &rgb] {
            let format = frames[0].format();
            // One frame's copy: padded samples (r = 1), and packed RGB in
            // rows of a whole block.
            let mut slot = (w as usize + 2) * h as usize;
            if format == PixelFormat::Rgb8 {
                slot += BLOCK * h as usize * 4;
            }
            for per_batch in [1, 2, 3, BATCH] {
                BATCHES_BYTES_SET.with(|b| b.set(Some(2 * per_batch * slot)));
                let mut cfg = StackConfig::new(w, h, format, n);
                cfg.focus.area_radius = 3;
                let views: Vec<_> = frames.iter().map(|f| f.view()).collect();
                let want = stack_reference(&cfg, &views).unwrap();
                let mut s = Stacker::new(cfg, Backend::Cpu).unwrap();
                for (k, f) in frames.iter().enumerate() {
                    s.push(f, k).unwrap();
                }
                let got = s.finish().unwrap();
                assert_same(
                    &got,
                    &want,
                    &format!("{format:?}, {per_batch} frames a batch"),
                );
            }
        }
        BATCHES_BYTES_SET.with(|b| b.set(None));
        assert_eq!(frames_per_batch(1 << 30), 1);
        assert_eq!(frames_per_batch(1), BATCH);
        // 2048² grey keeps whole batches; a 3-megapixel RGB frame does not.
        assert_eq!(frames_per_batch(2050 * 2048), BATCH);
        assert_eq!(frames_per_batch(2050 * 1536 + 2048 * 1536 * 4), 2);
    }

    #[test]
    fn a_job_panic_with_a_batch_handed_over_reaches_the_caller_and_drop_is_clean() {
        let (w, h, n) = (33u32, 17u32, 3 * BATCH + 5);
        let frames = noise(w, h, n);
        let cfg = StackConfig::new(w, h, PixelFormat::Gray8, n);
        // Fault 0: the job's own batch panics while the next one waits,
        // handed over (it comes back unprocessed, the panic in that flush).
        // Fault 1: the handed-over batch itself panics (the panic comes back
        // at the next flush, from the job's end).
        for fault in [0, 1] {
            one_thread().install(|| {
                FAULT_IN.with(|f| f.set(Some(fault)));
                let mut s = Stacker::new(cfg, Backend::Cpu).unwrap();
                let pushed = catch_unwind(AssertUnwindSafe(|| {
                    for (k, f) in frames.iter().enumerate() {
                        s.push(f, k).unwrap();
                    }
                }));
                assert!(pushed.is_err(), "fault {fault}: the panic reached push");
                FAULT_IN.with(|f| assert_eq!(f.get(), None, "fault {fault} fired"));
                // The engine is whole again: finishing and dropping it
                // neither hang nor panic.
                let _ = s.finish();
                drop(s);
            });
        }
    }
}
