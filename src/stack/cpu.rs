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

use std::any::Any;
#[cfg(test)]
use std::cell::Cell;
use std::panic::{catch_unwind, resume_unwind, AssertUnwindSafe};
use std::sync::{Arc, Mutex};

use crate::pool::lock;

use crossbeam_channel::{Receiver, Sender};
use rayon::prelude::*;

#[cfg(target_arch = "x86_64")]
mod avx512;

use super::{
    depth_and_confidence, fast_ln, height_by_recip, height_recip, peak_offset_from_logs,
    refined_offset, Neighbour, StackConfig, StackResult, SweepEngine, SweepParams, UNKNOWN,
};
use crate::error::Result;
use crate::focus::{measure_map, FocusMeasure, FocusParams};
use crate::frame::{luma, Frame, FrameView, PixelFormat, PixelSlice, Pixels};
use crate::simd::{simd_level, Simd};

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

/// An accumulator lane: u16 or u32.
trait Lane: Widen + bytemuck::Pod + Default + Send + Sync + PartialEq + PartialOrd {
    /// All ones: "not seen" for the neighbour values, and the true mask.
    const UNKNOWN: Self;
    const BITS: u32;
    /// Whether these lanes' AVX-512 selection takes the area's horizontal sum
    /// itself, from the vertical sums (narrow windows), rather than the IQM
    /// rows [`area_sum_row`] made.
    const KERNEL_SUMS_AREA: bool;
    /// The AVX-512 selection of one state row in these lanes.
    ///
    /// # Safety
    /// Only on CPUs that report AVX-512 F and BW.
    #[cfg(target_arch = "x86_64")]
    unsafe fn select_row_avx512(st: avx512::StateRow<'_, Self>, batch: &avx512::BatchRow<'_, Self>);
    fn from_u32(v: u32) -> Self;
    fn wadd(self, o: Self) -> Self;
    fn wsub(self, o: Self) -> Self;
    fn and(self, o: Self) -> Self;
    fn or(self, o: Self) -> Self;
    fn not(self) -> Self;
}

macro_rules! lane {
    ($t:ty, $kernel:path, $sums_area:expr) => {
        impl Lane for $t {
            const UNKNOWN: Self = <$t>::MAX;
            const BITS: u32 = <$t>::BITS;
            const KERNEL_SUMS_AREA: bool = $sums_area;
            #[cfg(target_arch = "x86_64")]
            #[inline(always)]
            unsafe fn select_row_avx512(
                st: avx512::StateRow<'_, Self>,
                batch: &avx512::BatchRow<'_, Self>,
            ) {
                // SAFETY: the caller's contract.
                unsafe { $kernel(st, batch) }
            }
            #[inline(always)]
            fn from_u32(v: u32) -> Self {
                v as $t
            }
            #[inline(always)]
            fn wadd(self, o: Self) -> Self {
                self.wrapping_add(o)
            }
            #[inline(always)]
            fn wsub(self, o: Self) -> Self {
                self.wrapping_sub(o)
            }
            #[inline(always)]
            fn and(self, o: Self) -> Self {
                self & o
            }
            #[inline(always)]
            fn or(self, o: Self) -> Self {
                self | o
            }
            #[inline(always)]
            fn not(self) -> Self {
                !self
            }
        }
    };
}
lane!(u16, avx512::select_row16, true);
lane!(u32, avx512::select_row32, false);

/// A value that widens to u32: a focus sample or a packed RGB pixel.
trait Widen: Copy {
    fn to_u32(self) -> u32;
}

impl Widen for u32 {
    #[inline(always)]
    fn to_u32(self) -> u32 {
        self
    }
}

/// A focus sample: u8 (grey or luma) or u16.
trait Sample: Widen + bytemuck::Pod + Default + Send + Sync {
    fn absdiff<L: Lane>(self, o: Self) -> L;
}

impl Sample for u8 {
    #[inline(always)]
    fn absdiff<L: Lane>(self, o: Self) -> L {
        L::from_u32(self.abs_diff(o) as u32)
    }
}

impl Widen for u8 {
    #[inline(always)]
    fn to_u32(self) -> u32 {
        self as u32
    }
}

impl Sample for u16 {
    #[inline(always)]
    fn absdiff<L: Lane>(self, o: Self) -> L {
        L::from_u32(self.abs_diff(o) as u32)
    }
}

impl Widen for u16 {
    #[inline(always)]
    fn to_u32(self) -> u32 {
        self as u32
    }
}

/// One frame of the batch: its plane, how it neighbours the previous push,
/// its focus samples as edge-padded rows (`pw` wide) and, for RGB, its packed
/// pixels (`wp` wide).
struct Slot<S> {
    plane: u32,
    nb: Neighbour,
    samples: Vec<S>,
    rgb: Vec<u32>,
    /// The focus value of every pixel, for measures other than IQM (`w` wide).
    map: Vec<u32>,
}

/// Width of the register blocks every row loop works in. Rows are padded to
/// a multiple of it, so no loop has a scalar tail; padded columns hold values
/// that are computed but never output.
const BLOCK: usize = 64;

/// The geometry every band shares.
#[derive(Clone, Copy)]
struct Geometry {
    w: usize,
    h: usize,
    r: usize,
    a: usize,
    /// `w` rounded up to a multiple of [`BLOCK`].
    wp: usize,
}

impl Geometry {
    /// Width of a padded sample row: r columns left, `wp − w + r` right.
    fn pw(&self) -> usize {
        self.wp + 2 * self.r
    }
    /// Length of a vertical-sum row and of the area sum's scratch rows: the
    /// `wp` columns, a of edge padding on either side, and one more block
    /// for the area sum's whole-block passes ([`area_sum_row`]).
    fn area_row(&self) -> usize {
        self.wp + 2 * self.a + BLOCK
    }
    fn clamp_row(&self, y: isize) -> usize {
        y.clamp(0, self.h as isize - 1) as usize
    }
}

fn block<T, const B: usize>(s: &[T], at: usize) -> &[T; B] {
    s[at..at + B]
        .try_into()
        .expect("rows are padded to whole blocks")
}

fn block_mut<T, const B: usize>(s: &mut [T], at: usize) -> &mut [T; B] {
    (&mut s[at..at + B])
        .try_into()
        .expect("rows are padded to whole blocks")
}

/// D of paper A Eq. (1) for one block of a row: `Σ |I(x,y) − I(x+p, y+q)|` over
/// the (2r+1)² neighbourhood, for x in x0..x0+BLOCK. `rows[q]` are the padded
/// sample rows y−r…y+r (clamped).
#[inline(always)]
fn disp_block<S: Sample, L: Lane>(rows: &[&[S]], r: usize, x0: usize) -> [L; BLOCK] {
    match r {
        // The paper's radius, unrolled so that the accumulator stays in registers.
        1 => disp_block_r::<S, L, 1>(rows, x0),
        _ => disp_block_r::<S, L, 0>(rows, x0),
    }
}

/// [`disp_block`] for a radius known at compile time (`R` ≥ 1), or given by
/// the number of rows (`R` = 0).
#[inline(always)]
fn disp_block_r<S: Sample, L: Lane, const R: usize>(rows: &[&[S]], x0: usize) -> [L; BLOCK] {
    let r = if R > 0 { R } else { rows.len() / 2 };
    let c: &[S; BLOCK] = block(rows[r], x0 + r);
    let mut acc = [L::default(); BLOCK];
    for q in 0..=2 * r {
        let row = rows[q];
        for p in 0..=2 * r {
            if q == r && p == r {
                continue;
            }
            let n: &[S; BLOCK] = block(row, x0 + p);
            for i in 0..BLOCK {
                acc[i] = acc[i].wadd(c[i].absdiff::<L>(n[i]));
            }
        }
    }
    acc
}

/// The horizontal half of the separable area sum: `out[x] = Σ_{j ≤ 2a} v[x + j]`.
/// Narrow windows are summed directly, one register block at a time; wide
/// ones (2a + 1 ≥ 9, the default a = 7) from power-of-two partial sums in
/// `scratch` (log₂ passes instead of 2a), added in whole-row passes. `v`
/// holds `out.len() + 2a` values and is, like every `scratch` row, BLOCK
/// longer ([`Geometry::area_row`]): the passes run in whole blocks to the
/// end, through values past the row that no output uses.
#[inline(always)]
fn area_sum_row<L: Lane>(v: &[L], a: usize, scratch: &mut [Vec<L>], out: &mut [L]) {
    let window = 2 * a + 1;
    let (n, len) = (out.len(), out.len() + 2 * a);
    debug_assert_eq!(v.len(), len + BLOCK);
    if window < 9 {
        for x0 in (0..n).step_by(BLOCK) {
            let mut acc: [L; BLOCK] = *block(v, x0);
            for j in 1..window {
                let t: &[L; BLOCK] = block(v, x0 + j);
                for i in 0..BLOCK {
                    acc[i] = acc[i].wadd(t[i]);
                }
            }
            *block_mut(out, x0) = acc;
        }
        return;
    }
    // scratch[j][x] = Σ_{i < 2^(j+1)} v[x + i], for x + 2^(j+1) ≤ len, in
    // whole blocks: the last one reads and writes into the rows' extra BLOCK.
    let levels = window.ilog2() as usize;
    for j in 0..levels {
        let half = 1 << j;
        let (done, rest) = scratch.split_at_mut(j);
        let prev: &[L] = if j == 0 { v } else { &done[j - 1] };
        let cur = &mut rest[0];
        let valid = len + 1 - 2 * half;
        for x0 in (0..valid).step_by(BLOCK) {
            let (p, q): (&[L; BLOCK], &[L; BLOCK]) = (block(prev, x0), block(prev, x0 + half));
            let c: &mut [L; BLOCK] = block_mut(cur, x0);
            for i in 0..BLOCK {
                c[i] = p[i].wadd(q[i]);
            }
        }
    }
    // The window's binary digits, added in one pass (a window below 64 has
    // at most 6; MAX_AREA_RADIUS allows 33): the number of terms is a
    // constant of each loop, so that its block accumulator stays in
    // registers (over a run-time number of terms it stayed on the stack).
    const _: () = assert!(2 * crate::focus::MAX_AREA_RADIUS + 1 < 64);
    let mut terms: [&[L]; 6] = [&[]; 6];
    let (mut count, mut offset) = (0, 0);
    for j in (0..=levels).rev() {
        if window >> j & 1 == 1 {
            terms[count] = &(if j == 0 { v } else { &scratch[j - 1] })[offset..offset + n];
            (count, offset) = (count + 1, offset + (1 << j));
        }
    }
    // Inlined, so that it is compiled for the caller's vector extension (a
    // function of its own got only the baseline's SSE2: 10 % of an a = 7
    // sweep at 128 bits a step).
    #[inline(always)]
    fn add<L: Lane, const K: usize>(terms: &[&[L]], out: &mut [L]) {
        let terms: &[&[L]; K] = terms[..K].try_into().expect("K terms");
        for x0 in (0..out.len()).step_by(BLOCK) {
            let mut acc: [L; BLOCK] = *block(terms[0], x0);
            for t in &terms[1..] {
                let t: &[L; BLOCK] = block(t, x0);
                for i in 0..BLOCK {
                    acc[i] = acc[i].wadd(t[i]);
                }
            }
            *block_mut(out, x0) = acc;
        }
    }
    match count {
        1 => out.copy_from_slice(terms[0]),
        2 => add::<L, 2>(&terms, out),
        3 => add::<L, 3>(&terms, out),
        4 => add::<L, 4>(&terms, out),
        5 => add::<L, 5>(&terms, out),
        _ => add::<L, 6>(&terms, out),
    }
}

/// A row band's share of the sweep state, and its scratch rows.
struct Band<L: Lane, P: Pix> {
    /// Image rows [y0, y1) owned by the band; state rows are `wp` wide.
    y0: usize,
    y1: usize,
    /// The best focus value so far and its plane (k*).
    best: Vec<L>,
    plane: Vec<L>,
    aif: Vec<P>,
    left: Vec<L>,
    right: Vec<L>,
    prev: Vec<L>,
    /// The focus sum over the sweep, `sum_hi · 2^BITS + sum_lo`.
    sum_lo: Vec<L>,
    sum_hi: Vec<L>,
    /// Per batch slot: a ring of the 2a+1 D rows around the current row.
    ring: Vec<Vec<L>>,
    /// Per batch slot: the running vertical area sum of the current row,
    /// stored from offset a, with a columns of edge padding on either side
    /// (and a block more, [`Geometry::area_row`]).
    vsum: Vec<Vec<L>>,
    /// Per batch slot, the IQM of the current row (`wp` wide).
    iqm: Vec<L>,
    /// Partial sums for [`area_sum_row`].
    area_scratch: Vec<Vec<L>>,
}

impl<L: Lane, P: Pix> Band<L, P> {
    /// A band of rows [y0, y1), its state reserved but not yet written.
    ///
    /// The memory is reserved here, on the engine's thread: it then comes
    /// from that thread's malloc arena. (Allocated by the pool's threads, the
    /// state of the successive stacks of a batch spread over their arenas,
    /// and the batch's peak memory grew with the number of stacks: 1.17× at
    /// 200 stacks against 10.) It is written by the first job that needs it
    /// ([`Band::ensure_state`]), on the pool, so that the bands take their
    /// page faults in parallel rather than on the caller's thread, and
    /// written before it is read: a zeroed allocation maps the kernel's zero
    /// page, and the first write after a read (the running maximum, the sums)
    /// would be a copy-on-write fault that flushes the TLB of every core (a
    /// quarter of the time of a whole `allfocus stack` run).
    fn new(g: Geometry, y0: usize, y1: usize) -> Self {
        let (n, ring, row) = Self::lens(g, y1 - y0);
        Band {
            y0,
            y1,
            best: Vec::with_capacity(n),
            plane: Vec::with_capacity(n),
            aif: Vec::with_capacity(n),
            left: Vec::with_capacity(n),
            right: Vec::with_capacity(n),
            prev: Vec::with_capacity(n),
            sum_lo: Vec::with_capacity(n),
            sum_hi: Vec::with_capacity(n),
            ring: (0..BATCH).map(|_| Vec::with_capacity(ring)).collect(),
            vsum: (0..BATCH).map(|_| Vec::with_capacity(row)).collect(),
            iqm: Vec::with_capacity(BATCH * g.wp),
            area_scratch: (0..(2 * g.a + 1).ilog2())
                .map(|_| Vec::with_capacity(row))
                .collect(),
        }
    }

    /// Lengths of a band of `rows` rows: its state, one slot's D ring, and a
    /// vertical-sum or scratch row.
    fn lens(g: Geometry, rows: usize) -> (usize, usize, usize) {
        (rows * g.wp, (2 * g.a + 1) * g.wp, g.area_row())
    }

    /// Writes the initial state and scratch rows, unless done before.
    fn ensure_state(&mut self, g: Geometry) {
        if !self.best.is_empty() {
            return;
        }
        let (n, ring, row) = Self::lens(g, self.y1 - self.y0);
        let zero = L::default();
        self.best.resize(n, zero);
        self.plane.resize(n, L::UNKNOWN);
        self.aif.resize(n, P::default());
        self.left.resize(n, L::UNKNOWN);
        self.right.resize(n, L::UNKNOWN);
        self.prev.resize(n, zero);
        self.sum_lo.resize(n, zero);
        self.sum_hi.resize(n, zero);
        self.ring.iter_mut().for_each(|v| v.resize(ring, zero));
        self.vsum.iter_mut().for_each(|v| v.resize(row, zero));
        self.iqm.resize(BATCH * g.wp, zero);
        self.area_scratch
            .iter_mut()
            .for_each(|v| v.resize(row, zero));
    }

    fn reset(&mut self) {
        self.best.fill(L::default());
        self.plane.fill(L::UNKNOWN);
        self.sum_lo.fill(L::default());
        self.sum_hi.fill(L::default());
    }

    /// [`Band::process`] compiled for the vector extension the CPU has.
    fn process_dispatch<S: Sample>(&mut self, simd: Simd, g: Geometry, slots: &[Slot<S>]) {
        self.ensure_state(g);
        match simd {
            Simd::Baseline => self.process(g, slots),
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `Simd::Avx2` is only detected on CPUs that report AVX2.
            Simd::Avx2 => unsafe { self.process_avx2(g, slots) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `Simd::Avx512` is only detected on CPUs that report AVX-512 F and BW.
            Simd::Avx512 => unsafe { self.process_avx512(g, slots) },
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx512bw,avx2")]
    unsafe fn process_avx512<S: Sample>(&mut self, g: Geometry, slots: &[Slot<S>]) {
        // SAFETY: this function runs only on CPUs with AVX-512 F and BW.
        unsafe { self.process_rows(g, slots, true) }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn process_avx2<S: Sample>(&mut self, g: Geometry, slots: &[Slot<S>]) {
        self.process(g, slots)
    }

    /// The state block of lanes `at..at + BLOCK`.
    #[inline(always)]
    fn state_block(&mut self, at: usize) -> StateBlock<'_, L, P> {
        StateBlock {
            best: block_mut(&mut self.best, at),
            plane: block_mut(&mut self.plane, at),
            aif: block_mut(&mut self.aif, at),
            left: block_mut(&mut self.left, at),
            right: block_mut(&mut self.right, at),
            prev: block_mut(&mut self.prev, at),
            sum_lo: block_mut(&mut self.sum_lo, at),
            sum_hi: block_mut(&mut self.sum_hi, at),
        }
    }

    /// Runs the band's rows of every frame in `slots` through the selection.
    #[inline(always)]
    fn process<S: Sample>(&mut self, g: Geometry, slots: &[Slot<S>]) {
        // SAFETY: no AVX-512 asked for.
        unsafe { self.process_rows(g, slots, false) }
    }

    /// [`Band::process`], with the hand-written AVX-512 kernels where
    /// `avx512` is set and they apply ([`Band::avx512_applies`]).
    ///
    /// # Safety
    /// `avx512` only on a CPU that reports AVX-512 F and BW.
    #[inline(always)]
    unsafe fn process_rows<S: Sample>(&mut self, g: Geometry, slots: &[Slot<S>], avx512: bool) {
        let (a, wp, n_ring) = (g.a, g.wp, 2 * g.a as isize + 1);
        let y0 = self.y0 as isize;
        let mut rows: [&[S]; 2 * crate::focus::MAX_DISPERSION_RADIUS as usize + 1] = [&[]; 17];
        // The hand-written kernels: grey bytes, IQM, AVX-512 (D for r = 1,
        // the selection for every r; u16 or u32 lanes).
        let fast = avx512 && Self::avx512_applies(slots);
        for y in self.y0..self.y1 {
            for (s, slot) in slots.iter().enumerate() {
                let iqm_row = &mut self.iqm[s * wp..(s + 1) * wp];
                if slot.map.is_empty() {
                    let (ring, vsum) = (&mut self.ring[s], &mut self.vsum[s]);
                    let vs = &mut vsum[a..a + wp];
                    // The D rows entering the window: all 2a+1 on the band's first
                    // row, then one per row (the running vertical sum).
                    let entering = if y == self.y0 {
                        vs.iter_mut().for_each(|v| *v = L::default());
                        y0 - a as isize..y0 + a as isize + 1
                    } else {
                        y as isize + a as isize..y as isize + a as isize + 1
                    };
                    for vy in entering {
                        let yc = g.clamp_row(vy);
                        let at = vy.rem_euclid(n_ring) as usize * wp;
                        let leaving = y != self.y0;
                        let row_at = |q: usize| {
                            let yy = g.clamp_row(yc as isize + q as isize - g.r as isize);
                            &slot.samples[yy * g.pw()..(yy + 1) * g.pw()]
                        };
                        #[cfg(target_arch = "x86_64")]
                        if fast && g.r == 1 {
                            use bytemuck::cast_slice;
                            let rows = [row_at(0), row_at(1), row_at(2)];
                            let rows = [
                                cast_slice(rows[0]),
                                cast_slice(rows[1]),
                                cast_slice(rows[2]),
                            ];
                            let ring = &mut ring[at..at + wp];
                            // SAFETY: `fast` implies `avx512`, which the caller sets
                            // only on CPUs that report AVX-512 F and BW.
                            unsafe { avx512::disp_row_r1(rows, ring, vs, leaving) };
                            continue;
                        }
                        for (q, row) in rows.iter_mut().enumerate().take(2 * g.r + 1) {
                            *row = row_at(q);
                        }
                        for x0 in (0..wp).step_by(BLOCK) {
                            let d: [L; BLOCK] = disp_block(&rows[..=2 * g.r], g.r, x0);
                            let old: &mut [L; BLOCK] = block_mut(ring, at + x0);
                            let v: &mut [L; BLOCK] = block_mut(vs, x0);
                            for i in 0..BLOCK {
                                let out = if leaving { old[i] } else { L::default() };
                                v[i] = v[i].wadd(d[i]).wsub(out);
                                old[i] = d[i];
                            }
                        }
                    }
                    // Clamp the area sum at the left and right image edges.
                    let (first, last) = (vsum[a], vsum[a + g.w - 1]);
                    vsum[..a].iter_mut().for_each(|v| *v = first);
                    vsum[a + g.w..a + g.w + a]
                        .iter_mut()
                        .for_each(|v| *v = last);
                    // Where the fast selection sums the area's rows itself.
                    if !(fast && L::KERNEL_SUMS_AREA) {
                        area_sum_row(vsum, a, &mut self.area_scratch, iqm_row);
                    }
                } else {
                    // A measure computed ahead into a map (all but IQM).
                    for (o, &v) in iqm_row.iter_mut().zip(&slot.map[y * g.w..(y + 1) * g.w]) {
                        *o = L::from_u32(v);
                    }
                }
            }
            // The selection of every frame of the batch.
            let o = (y - self.y0) * wp;
            #[cfg(target_arch = "x86_64")]
            if fast {
                // SAFETY: as for `disp_row_r1` above.
                unsafe { self.select_row_avx512(g, o, y, slots) };
                continue;
            }
            for (s, slot) in slots.iter().enumerate() {
                let (k, nb) = (slot.plane, slot.nb);
                for x0 in (0..wp).step_by(BLOCK) {
                    let iqm: [L; BLOCK] = *block(&self.iqm, s * wp + x0);
                    // The AIF's source pixels are read in the blend itself: a
                    // copy loop of their own was left to byte inserts.
                    if slot.rgb.is_empty() {
                        let src: &[S; BLOCK] = block(&slot.samples, y * g.pw() + g.r + x0);
                        select_block(&iqm, src, self.state_block(o + x0), k, nb);
                    } else {
                        let src: &[u32; BLOCK] = block(&slot.rgb, y * wp + x0);
                        select_block(&iqm, src, self.state_block(o + x0), k, nb);
                    }
                }
            }
        }
    }
}

impl<L: Lane, P: Pix> Band<L, P> {
    /// Whether the hand-written AVX-512 kernels are written for this engine and
    /// batch: 8-bit grey samples and AIF, the IQM.
    fn avx512_applies<S: Sample>(slots: &[Slot<S>]) -> bool {
        let one_byte = std::mem::size_of::<S>() == 1 && std::mem::size_of::<P>() == 1;
        let iqm_grey = slots.iter().all(|s| s.rgb.is_empty() && s.map.is_empty());
        one_byte && iqm_grey
    }

    /// Runs state row `o` (image row `y`) through the AVX-512 selection: from
    /// the batch's vertical sums where the kernel takes the area's horizontal
    /// sums on the way ([`Lane::KERNEL_SUMS_AREA`]), else from its IQM rows.
    /// Only where [`Band::avx512_applies`].
    ///
    /// # Safety
    /// Only on CPUs that report AVX-512 F and BW.
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn select_row_avx512<S: Sample>(
        &mut self,
        g: Geometry,
        o: usize,
        y: usize,
        slots: &[Slot<S>],
    ) {
        use bytemuck::cast_slice;
        let (wp, row, at) = (g.wp, o..o + g.wp, y * g.pw() + g.r);
        let mut batch = avx512::BatchRow {
            n: slots.len(),
            window: if L::KERNEL_SUMS_AREA { 2 * g.a + 1 } else { 1 },
            rows: [&[]; BATCH],
            src: [&[]; BATCH],
            plane: [0; BATCH],
            nb: [Neighbour::None; BATCH],
        };
        for (s, slot) in slots.iter().enumerate() {
            batch.rows[s] = if L::KERNEL_SUMS_AREA {
                &self.vsum[s][..wp + 2 * g.a]
            } else {
                &self.iqm[s * wp..(s + 1) * wp]
            };
            batch.src[s] = cast_slice(&slot.samples[at..at + wp]);
            batch.plane[s] = slot.plane;
            batch.nb[s] = slot.nb;
        }
        let st = avx512::StateRow {
            best: &mut self.best[row.clone()],
            plane: &mut self.plane[row.clone()],
            // One-byte pixels: `avx512_applies`.
            aif: bytemuck::cast_slice_mut(&mut self.aif[row.clone()]),
            left: &mut self.left[row.clone()],
            right: &mut self.right[row.clone()],
            prev: &mut self.prev[row.clone()],
            sum_lo: &mut self.sum_lo[row.clone()],
            sum_hi: &mut self.sum_hi[row],
        };
        // SAFETY: this function's own contract.
        unsafe { L::select_row_avx512(st, &batch) }
    }

    /// [`Band::finalize`] compiled for the vector extension the CPU has.
    fn finalize_dispatch(
        &self,
        simd: Simd,
        g: Geometry,
        p: &SweepParams,
        recip: u64,
        o: &mut OutputsMut<'_, P>,
    ) {
        match simd {
            Simd::Baseline => self.finalize(g, p, recip, o),
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `Simd::Avx2` is only detected on CPUs that report AVX2.
            Simd::Avx2 => unsafe { self.finalize_avx2(g, p, recip, o) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `Simd::Avx512` is only detected on CPUs that report AVX-512 F and BW.
            Simd::Avx512 => unsafe { self.finalize_avx512(g, p, recip, o) },
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx512bw,avx2")]
    unsafe fn finalize_avx512(
        &self,
        g: Geometry,
        p: &SweepParams,
        recip: u64,
        o: &mut OutputsMut<'_, P>,
    ) {
        self.finalize(g, p, recip, o)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn finalize_avx2(
        &self,
        g: Geometry,
        p: &SweepParams,
        recip: u64,
        o: &mut OutputsMut<'_, P>,
    ) {
        self.finalize(g, p, recip, o)
    }

    /// Finalises the band's pixels ([`super::finalize_pixel`]) into `o`, the band's
    /// rows of the outputs, one register block at a time: the float work
    /// (three logarithms and the divisions) runs in vector lanes.
    #[inline(always)]
    fn finalize(&self, g: Geometry, p: &SweepParams, recip: u64, o: &mut OutputsMut<'_, P>) {
        for y in 0..self.y1 - self.y0 {
            for x0 in (0..g.wp).step_by(BLOCK) {
                let at = y * g.wp + x0;
                let state = FinalState {
                    best: block(&self.best, at),
                    plane: block(&self.plane, at),
                    left: block(&self.left, at),
                    right: block(&self.right, at),
                    sum_lo: block(&self.sum_lo, at),
                    sum_hi: block(&self.sum_hi, at),
                };
                let (n, i0) = (BLOCK.min(g.w - x0.min(g.w)), y * g.w + x0);
                if n == BLOCK {
                    // Straight into the outputs.
                    finalize_block(
                        p,
                        recip,
                        &state,
                        FinalBlock {
                            index: block_mut(o.index, i0),
                            height: block_mut(o.height, i0),
                            peak: block_mut(o.peak, i0),
                            depth: block_mut(o.depth, i0),
                            confidence: block_mut(o.confidence, i0),
                        },
                    );
                } else {
                    // The row's last, partial block, through scratch.
                    let (mut index, mut height, mut peak) = ([0; BLOCK], [0; BLOCK], [0; BLOCK]);
                    let (mut depth, mut confidence) = ([0.0; BLOCK], [0.0; BLOCK]);
                    let out = FinalBlock {
                        index: &mut index,
                        height: &mut height,
                        peak: &mut peak,
                        depth: &mut depth,
                        confidence: &mut confidence,
                    };
                    finalize_block(p, recip, &state, out);
                    o.index[i0..i0 + n].copy_from_slice(&index[..n]);
                    o.height[i0..i0 + n].copy_from_slice(&height[..n]);
                    o.peak[i0..i0 + n].copy_from_slice(&peak[..n]);
                    o.depth[i0..i0 + n].copy_from_slice(&depth[..n]);
                    o.confidence[i0..i0 + n].copy_from_slice(&confidence[..n]);
                }
            }
            o.aif[y * g.w..(y + 1) * g.w].copy_from_slice(&self.aif[y * g.wp..y * g.wp + g.w]);
        }
    }
}

/// One block of the state [`finalize_block`] reads.
struct FinalState<'a, L> {
    best: &'a [L; BLOCK],
    plane: &'a [L; BLOCK],
    left: &'a [L; BLOCK],
    right: &'a [L; BLOCK],
    sum_lo: &'a [L; BLOCK],
    sum_hi: &'a [L; BLOCK],
}

/// One block of the outputs [`finalize_block`] writes.
struct FinalBlock<'a> {
    index: &'a mut [u16; BLOCK],
    height: &'a mut [u8; BLOCK],
    peak: &'a mut [u32; BLOCK],
    depth: &'a mut [f32; BLOCK],
    confidence: &'a mut [f32; BLOCK],
}

/// [`super::finalize_pixel`] over one block: the same steps, in one loop
/// over the lanes with no scratch to clear, so that it vectorises whole.
#[inline(always)]
fn finalize_block<L: Lane>(p: &SweepParams, recip: u64, st: &FinalState<'_, L>, o: FinalBlock<'_>) {
    let un = |v: L| if v == L::UNKNOWN { UNKNOWN } else { v.to_u32() };
    for i in 0..BLOCK {
        let (plane, iqm) = (st.plane[i].to_u32(), st.best[i].to_u32());
        let (l, r) = (un(st.left[i]), un(st.right[i]));
        let sum = (st.sum_hi[i].to_u32() as u64) << L::BITS | st.sum_lo[i].to_u32() as u64;
        let sum = (sum >> 32) as u32 as f32 * 4294967296.0 + sum as u32 as f32;
        let logs = [fast_ln(l as f32), fast_ln(iqm as f32), fast_ln(r as f32)];
        let offset = refined_offset(p, plane, l, r, peak_offset_from_logs(l, iqm, r, logs));
        (o.depth[i], o.confidence[i]) = depth_and_confidence(p, plane, iqm, offset, sum);
        o.index[i] = plane as u16;
        o.height[i] = height_by_recip(plane, recip);
        o.peak[i] = iqm;
    }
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
struct Engine<L: Lane, S: Sample, P: Pix> {
    g: Geometry,
    measure: FocusMeasure,
    focus: FocusParams,
    /// Empty while a job holds them.
    bands: Vec<Band<L, P>>,
    /// The batch being filled.
    slots: Vec<Slot<S>>,
    /// The other batch; empty while a job holds it.
    spare: Vec<Slot<S>>,
    filled: usize,
    simd: Simd,
    /// Whether a job holds the bands and the spare batch.
    in_flight: bool,
    /// The batch handed to the job in flight, if it still runs.
    handoff: Arc<Mutex<Handoff<S>>>,
    /// A job hands back finished batches and, when it ends, the bands.
    done_tx: Sender<Done<L, S, P>>,
    done_rx: Receiver<Done<L, S, P>>,
}

/// A full batch waiting for the running job, and whether a job runs: the job
/// reads both under the lock before it ends, so a batch put here while
/// `running` is always picked up.
struct Handoff<S> {
    running: bool,
    next: Option<(Vec<Slot<S>>, usize)>,
}

/// What a job hands back.
enum Done<L: Lane, S: Sample, P: Pix> {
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
fn band_rows(h: usize) -> usize {
    let threads = rayon::current_num_threads().max(1);
    h.div_ceil(4 * threads).clamp(16, 128).min(h)
}

impl<L: Lane, S: Sample, P: Pix> Engine<L, S, P> {
    fn new(c: &StackConfig) -> Self {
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
    fn push_with<F>(&mut self, frame: &FrameView<'_>, plane: u32, nb: Neighbour, fill: F)
    where
        F: Fn(&mut [S], &mut [u32], usize) + Sync,
    {
        let g = self.g;
        let slot = &mut self.slots[self.filled];
        slot.plane = plane;
        slot.nb = nb;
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
    fn flush(&mut self) {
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
                tests::HANDOFFS.with(|c| c.set(c.get() + 1));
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
                    tests::injected_fault();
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
    fn wait(&mut self) {
        if let Some(panic) = self.join() {
            resume_unwind(panic);
        }
    }

    /// [`Engine::wait`], returning the job's panic instead of resuming it.
    fn join(&mut self) -> Option<Box<dyn Any + Send>> {
        if !self.in_flight {
            return None;
        }
        let done = self.recv();
        self.ended(done)
    }

    /// The job's next message; on a pool thread it helps the pool meanwhile
    /// ([`crate::pool::recv_helping_pool`]).
    fn recv(&self) -> Done<L, S, P> {
        crate::pool::recv_helping_pool(&self.done_rx)
            .expect("the engine holds a sender, and a job always sends")
    }

    /// Takes back what an ended job returns; its panic, if it had one.
    fn ended(&mut self, done: Done<L, S, P>) -> Option<Box<dyn Any + Send>> {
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
    fn finish(&mut self, p: &SweepParams, out: &mut Outputs<P>) {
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

/// Per-pixel outputs of a sweep.
#[derive(Default)]
struct Outputs<P> {
    index: Vec<u16>,
    height: Vec<u8>,
    peak: Vec<u32>,
    depth: Vec<f32>,
    confidence: Vec<f32>,
    aif: Vec<P>,
}

/// Mutable views of a run of [`Outputs`] pixels.
struct OutputsMut<'a, P> {
    index: &'a mut [u16],
    height: &'a mut [u8],
    peak: &'a mut [u32],
    depth: &'a mut [f32],
    confidence: &'a mut [f32],
    aif: &'a mut [P],
}

impl<P: Pix> Outputs<P> {
    /// Sizes every output for `n` pixels. A new buffer comes zeroed from the
    /// allocator (fresh pages, not yet touched): the bands' finalisation
    /// then takes its page faults in parallel, rather than this thread
    /// zeroing 16 bytes a pixel alone (1 ms at 512²).
    fn resize(&mut self, n: usize) {
        use crate::buf::resize_zeroed;
        resize_zeroed(&mut self.index, n, 0);
        resize_zeroed(&mut self.height, n, 0);
        resize_zeroed(&mut self.peak, n, 0);
        resize_zeroed(&mut self.depth, n, 0.0);
        resize_zeroed(&mut self.confidence, n, 0.0);
        resize_zeroed(&mut self.aif, n, P::default());
    }
    fn split(&mut self) -> OutputsMut<'_, P> {
        OutputsMut {
            index: &mut self.index,
            height: &mut self.height,
            peak: &mut self.peak,
            depth: &mut self.depth,
            confidence: &mut self.confidence,
            aif: &mut self.aif,
        }
    }
}

impl<P> OutputsMut<'_, P> {
    fn split_at(self, m: usize) -> (Self, Self) {
        let (a0, a1) = self.index.split_at_mut(m);
        let (b0, b1) = self.height.split_at_mut(m);
        let (c0, c1) = self.peak.split_at_mut(m);
        let (d0, d1) = self.depth.split_at_mut(m);
        let (e0, e1) = self.confidence.split_at_mut(m);
        let (f0, f1) = self.aif.split_at_mut(m);
        (
            OutputsMut {
                index: a0,
                height: b0,
                peak: c0,
                depth: d0,
                confidence: e0,
                aif: f0,
            },
            OutputsMut {
                index: a1,
                height: b1,
                peak: c1,
                depth: d1,
                confidence: e1,
                aif: f1,
            },
        )
    }
}

/// A pixel of the AIF store: u8, u16, or packed RGB in a u32.
trait Pix: bytemuck::Pod + Default + Send + Sync {
    /// `if mask != 0 { new } else { old }`, written as bit operations so that
    /// the loop vectorises; `mask` is all ones or all zeros.
    fn blend(mask: u32, new: Self, old: Self) -> Self;
    fn from_u32(v: u32) -> Self;
    /// Takes a reusable buffer out of an earlier AIF, if it has this layout.
    fn take(pixels: &mut Pixels) -> Vec<Self>;
    fn into_pixels(v: Vec<Self>) -> Pixels;
}

/// The grey AIF stores: the pixel type and its [`Pixels`] variant.
macro_rules! grey_pix {
    ($t:ty, $variant:ident) => {
        impl Pix for $t {
            #[inline(always)]
            fn blend(mask: u32, new: Self, old: Self) -> Self {
                let m = mask as $t;
                (new & m) | (old & !m)
            }
            #[inline(always)]
            fn from_u32(v: u32) -> Self {
                v as $t
            }
            fn take(pixels: &mut Pixels) -> Vec<Self> {
                match pixels {
                    Pixels::$variant(v) => std::mem::take(v),
                    _ => Vec::new(),
                }
            }
            fn into_pixels(v: Vec<Self>) -> Pixels {
                Pixels::$variant(v)
            }
        }
    };
}
grey_pix!(u8, Gray8);
grey_pix!(u16, Gray16);

impl Pix for u32 {
    #[inline(always)]
    fn blend(mask: u32, new: Self, old: Self) -> Self {
        (new & mask) | (old & !mask)
    }
    #[inline(always)]
    fn from_u32(v: u32) -> Self {
        v
    }
    fn take(_: &mut Pixels) -> Vec<Self> {
        Vec::new()
    }
    fn into_pixels(v: Vec<Self>) -> Pixels {
        Pixels::Rgb8(
            v.iter()
                .flat_map(|&p| [p as u8, (p >> 8) as u8, (p >> 16) as u8])
                .collect(),
        )
    }
}

/// One block of the sweep state.
struct StateBlock<'a, L: Lane, P> {
    best: &'a mut [L; BLOCK],
    plane: &'a mut [L; BLOCK],
    aif: &'a mut [P; BLOCK],
    left: &'a mut [L; BLOCK],
    right: &'a mut [L; BLOCK],
    prev: &'a mut [L; BLOCK],
    sum_lo: &'a mut [L; BLOCK],
    sum_hi: &'a mut [L; BLOCK],
}

/// `if m { a } else { b }` for lanes, with `m` all ones or all zeros.
#[inline(always)]
fn pick<L: Lane>(m: L, a: L, b: L) -> L {
    L::or(L::and(m, a), L::and(L::not(m), b))
}

/// The running max-focus selection of one frame over one block, branch-free
/// (the CPU twin of `select.wgsl`): frame k wins where `IQM > best`, or
/// `IQM = best` and `k < k*` (lowest plane wins ties, so the order of pushes
/// does not matter). It also keeps the focus values beside the best plane
/// (`left` at k*−1, `right` at k*+1) when frames arrive in plane order, and the
/// running focus sum for the confidence. Everything but the AIF runs in one
/// lane width, which is what lets the loop vectorise as one.
#[inline(always)]
fn select_block<L: Lane, P: Pix, Q: Widen>(
    iqm: &[L; BLOCK],
    src: &[Q; BLOCK],
    st: StateBlock<'_, L, P>,
    plane: u32,
    nb: Neighbour,
) {
    let (ones, zero) = (L::UNKNOWN, L::default());
    let mask = |b: bool| if b { ones } else { zero };
    let k = L::from_u32(plane);
    // The best plane before this frame was the previous frame's (k ∓ 1).
    let was_best = match nb {
        Neighbour::Below => L::from_u32(plane.wrapping_sub(1)),
        Neighbour::Above => L::from_u32(plane.wrapping_add(1)),
        Neighbour::None => ones,
    };
    // The block is worked on in local copies: they cannot alias, so the loop
    // vectorises without run-time overlap checks (8 arrays are too many).
    let (mut best, mut best_plane) = (*st.best, *st.plane);
    let (mut sum_lo, mut sum_hi) = (*st.sum_lo, *st.sum_hi);
    // `towards_prev` is the neighbour the previous frame was; `towards_this`
    // the one this frame becomes while the best plane stays the previous one.
    let (mut towards_prev, mut towards_this) = if nb == Neighbour::Above {
        (*st.right, *st.left)
    } else {
        (*st.left, *st.right)
    };
    let in_order = nb != Neighbour::None;
    let before = if in_order { *st.prev } else { [ones; BLOCK] };
    for i in 0..BLOCK {
        let v = iqm[i];
        let b = mask((v > best[i]) | ((v == best[i]) & (k < best_plane[i])));
        best[i] = pick(b, v, best[i]);
        best_plane[i] = pick(b, k, best_plane[i]);
        // The sum's low half wraps exactly when it becomes smaller than `v`.
        let lo = sum_lo[i].wadd(v);
        sum_hi[i] = sum_hi[i].wsub(mask(lo < v));
        sum_lo[i] = lo;
        // A new best has not seen its other side yet; out of order, no
        // neighbour is known.
        let prev_best = mask(in_order & (best_plane[i] == was_best));
        towards_prev[i] = pick(b, before[i], towards_prev[i]);
        towards_this[i] = pick(b, ones, pick(prev_best, v, towards_this[i]));
    }
    (*st.best, *st.plane) = (best, best_plane);
    (*st.sum_lo, *st.sum_hi) = (sum_lo, sum_hi);
    if nb == Neighbour::Above {
        (*st.right, *st.left) = (towards_prev, towards_this);
    } else {
        (*st.left, *st.right) = (towards_prev, towards_this);
    }
    // After the update, "this frame is the new best" is `plane == k` (planes
    // are unique within a sweep); a loop of its own, as the AIF's width may
    // differ from the lanes'.
    let mut aif = *st.aif;
    for i in 0..BLOCK {
        let m = if best_plane[i] == k { u32::MAX } else { 0 };
        aif[i] = P::blend(m, P::from_u32(src[i].to_u32()), aif[i]);
    }
    *st.aif = aif;
    *st.prev = *iqm;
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

    fn push(&mut self, frame: FrameView<'_>, plane: u32, nb: Neighbour) -> Result<()> {
        let w = self.config.width as usize;
        match (&mut self.inner, frame.pixels()) {
            (Inner::Gray8Narrow(e), PixelSlice::Gray8(s)) => {
                e.push_with(&frame, plane, nb, copy_gray(s, w))
            }
            (Inner::Gray8Wide(e), PixelSlice::Gray8(s)) => {
                e.push_with(&frame, plane, nb, copy_gray(s, w))
            }
            (Inner::Gray16(e), PixelSlice::Gray16(s)) => {
                e.push_with(&frame, plane, nb, copy_gray(s, w))
            }
            (Inner::Rgb8Narrow(e), PixelSlice::Rgb8(s)) => {
                e.push_with(&frame, plane, nb, copy_rgb(s, w, e.simd))
            }
            (Inner::Rgb8Wide(e), PixelSlice::Rgb8(s)) => {
                e.push_with(&frame, plane, nb, copy_rgb(s, w, e.simd))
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
