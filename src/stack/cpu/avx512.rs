//! The two hot loops of the 8-bit grey IQM engines (Gray8: the benchmark's
//! 5×5 window on u16 lanes, the default 15×15 one on u32 lanes), hand-written
//! for AVX-512BW: D of paper A Eq. (1) for r = 1, and the running max-focus
//! selection (any r).
//!
//! Why by hand, when the rest of the engine is left to the autovectoriser:
//! - D: LLVM takes `u8::abs_diff` byte-wide in half registers and widens each
//!   of the eight differences before adding (about 80 operations per 64
//!   pixels); here the differences are taken on whole registers of bytes and
//!   summed in pairs by `vpmaddubsw` (about 48).
//! - The selection: [`super::select::select_block`] is the same selection for the
//!   autovectoriser, and LLVM keeps its state in memory, one frame at a time,
//!   blending with masked stores. Run over a whole batch per block, those
//!   masked stores are read back at once, and the store forwarding they
//!   defeat costs more than the batching saves. Here a block's state (best
//!   value, k*, both neighbours, the previous value, the focus sum) lives in
//!   14 zmm registers for the whole batch: loaded and stored once per batch
//!   instead of once per frame.
//!
//! Both are bit-identical to the portable paths; the proptests check them
//! against the reference like every other path (`ALLFOCUS_SIMD=avx2` selects
//! the portable code on an AVX-512 machine).

use std::arch::x86_64::*;

use bytemuck::Pod;

use super::{BATCH, BLOCK};
use crate::stack::Neighbour;

/// One row of a band's sweep state in lanes `L` (u16 or u32), `wp` wide.
pub(super) struct StateRow<'a, L> {
    pub best: &'a mut [L],
    pub plane: &'a mut [L],
    pub aif: &'a mut [u8],
    pub left: &'a mut [L],
    pub right: &'a mut [L],
    pub prev: &'a mut [L],
    pub sum_lo: &'a mut [L],
    pub sum_hi: &'a mut [L],
}

/// The batch's frames at one row: `rows[s]` is frame s's vertical area sums
/// (`wp + window − 1` lanes, edge-clamped), whose horizontal `window`-wide
/// sums are its IQM; with `window` 1 they are the IQM itself. Then the
/// frames' samples, planes and neighbours.
pub(super) struct BatchRow<'a, L> {
    pub n: usize,
    pub window: usize,
    pub rows: [&'a [L]; BATCH],
    pub src: [&'a [u8]; BATCH],
    pub plane: [u32; BATCH],
    pub nb: [Neighbour; BATCH],
}

/// The 64 bytes at `s[at..]`.
#[inline]
#[target_feature(enable = "avx512f,avx512bw")]
fn load<L: Pod>(s: &[L], at: usize) -> __m512i {
    const { assert!(64 % size_of::<L>() == 0, "whole lanes per register") };
    let s = &s[at..at + 64 / size_of::<L>()];
    // SAFETY: `s` holds 64 bytes; the load is unaligned.
    unsafe { _mm512_loadu_si512(s.as_ptr().cast()) }
}

/// Stores `v` into the 64 bytes at `s[at..]`.
#[inline]
#[target_feature(enable = "avx512f,avx512bw")]
fn store<L: Pod>(s: &mut [L], at: usize, v: __m512i) {
    const { assert!(64 % size_of::<L>() == 0, "whole lanes per register") };
    let s = &mut s[at..at + 64 / size_of::<L>()];
    // SAFETY: as in `load`.
    unsafe { _mm512_storeu_si512(s.as_mut_ptr().cast(), v) }
}

/// One D row entering the running vertical area sum, for r = 1 (the CPU twin
/// of `iqm.wgsl`'s inner sum, like [`super::kernel::disp_block`]): with `rows` the
/// padded sample rows y−1, y, y+1 (clamped), `d = Σ |I(x,y) − I(x+p,y+q)|`
/// over the 3×3 neighbourhood, then `vs += d − ring` (`− ring` only where
/// `leaving`) and `ring = d`, in lanes `L` (u16 or u32).
///
/// The eight differences are taken on bytes, 64 pixels at a time, and summed
/// in pairs into 16 bits by `vpmaddubsw` on the pairs interleaved;
/// `vpunpck*bw` works within 128-bit lanes, so the sums come out in two
/// registers of interleaved quarters, put back in pixel order by one
/// `vpermt2q` each.
#[target_feature(enable = "avx512f,avx512bw")]
pub(super) fn disp_row_r1<L: Pod>(rows: [&[u8]; 3], ring: &mut [L], vs: &mut [L], leaving: bool) {
    const {
        assert!(
            size_of::<L>() == 2 || size_of::<L>() == 4,
            "u16 or u32 lanes"
        )
    };
    const NEIGHBOURS: [(usize, usize); 8] = [
        (0, 0),
        (0, 1),
        (0, 2),
        (1, 0),
        (1, 2),
        (2, 0),
        (2, 1),
        (2, 2),
    ];
    let ones = _mm512_set1_epi8(1);
    let (first, second) = (
        _mm512_set_epi64(11, 10, 3, 2, 9, 8, 1, 0),
        _mm512_set_epi64(15, 14, 7, 6, 13, 12, 5, 4),
    );
    for x0 in (0..vs.len()).step_by(BLOCK) {
        let c = load(rows[1], x0 + 1);
        let mut diff = [_mm512_setzero_si512(); 8];
        for (d, &(q, p)) in diff.iter_mut().zip(&NEIGHBOURS) {
            let n = load(rows[q], x0 + p);
            *d = _mm512_sub_epi8(_mm512_max_epu8(c, n), _mm512_min_epu8(c, n));
        }
        let (mut lo, mut hi) = (_mm512_setzero_si512(), _mm512_setzero_si512());
        for pair in diff.chunks_exact(2) {
            let (a, b) = (pair[0], pair[1]);
            lo = _mm512_add_epi16(lo, _mm512_maddubs_epi16(_mm512_unpacklo_epi8(a, b), ones));
            hi = _mm512_add_epi16(hi, _mm512_maddubs_epi16(_mm512_unpackhi_epi8(a, b), ones));
        }
        let d = [
            _mm512_permutex2var_epi64(lo, first, hi),
            _mm512_permutex2var_epi64(lo, second, hi),
        ];
        for (h, d) in d.into_iter().enumerate() {
            let at = x0 + 32 * h;
            if size_of::<L>() == 2 {
                let mut v = _mm512_add_epi16(load(vs, at), d);
                if leaving {
                    v = _mm512_sub_epi16(v, load(ring, at));
                }
                store(vs, at, v);
                store(ring, at, d);
            } else {
                let halves = [_mm512_castsi512_si256(d), _mm512_extracti64x4_epi64::<1>(d)];
                for (q, d) in halves.into_iter().enumerate() {
                    let (at, d) = (at + 16 * q, _mm512_cvtepu16_epi32(d));
                    let mut v = _mm512_add_epi32(load(vs, at), d);
                    if leaving {
                        v = _mm512_sub_epi32(v, load(ring, at));
                    }
                    store(vs, at, v);
                    store(ring, at, d);
                }
            }
        }
    }
}

/// The selection kernel for one lane width: [`super::kernel::area_sum_row`] (for a
/// window known at compile time, `W`, or `batch.window` where `W` is 0) and
/// [`super::select::select_block`] for every frame of `batch`, over one state row;
/// bit-identical to running them frame by frame. One body for both widths,
/// with the width's intrinsics as arguments.
macro_rules! select_kernel {
    ($name:ident, $lane:ty, $signed:ty, $set1:ident, $gt:ident, $eq:ident, $lt:ident,
     $mov:ident, $add:ident, $mask_add:ident) => {
        #[inline]
        #[target_feature(enable = "avx512f,avx512bw")]
        fn $name<const W: usize>(st: StateRow<'_, $lane>, batch: &BatchRow<'_, $lane>) {
            // Lanes per register; the state is worked on two registers wide.
            const LANES: usize = 64 / size_of::<$lane>();
            let window = if W > 0 { W } else { batch.window };
            let (ones, one) = ($set1(-1), $set1(1));
            for x0 in (0..st.best.len()).step_by(BLOCK) {
                let mut aif = load(st.aif, x0);
                for sub in (x0..x0 + BLOCK).step_by(2 * LANES) {
                    let at = [sub, sub + LANES];
                    let pair = |s: &[$lane]| [load(s, at[0]), load(s, at[1])];
                    let (mut best, mut plane) = (pair(st.best), pair(st.plane));
                    let (mut left, mut right) = (pair(st.left), pair(st.right));
                    let mut prev = pair(st.prev);
                    let (mut sum_lo, mut sum_hi) = (pair(st.sum_lo), pair(st.sum_hi));
                    for s in 0..batch.n {
                        let (k, nb) = (batch.plane[s], batch.nb[s]);
                        let kv = $set1(k as $lane as $signed);
                        // The best plane before this frame was the previous
                        // frame's (k ∓ 1).
                        let was_best = match nb {
                            Neighbour::Below => k.wrapping_sub(1),
                            Neighbour::Above => k.wrapping_add(1),
                            Neighbour::None => u32::MAX,
                        };
                        let was_best = $set1(was_best as $lane as $signed);
                        let in_order = nb != Neighbour::None;
                        // `left` is the neighbour the previous frame was,
                        // `right` the one this frame becomes while the best
                        // plane stays the previous one: swapped around a
                        // down-sweep's frame (register renames).
                        let down = nb == Neighbour::Above;
                        if down {
                            std::mem::swap(&mut left, &mut right);
                        }
                        let mut is_new_best = 0u64;
                        for h in 0..2 {
                            // The IQM: the horizontal half of the area sum.
                            let row = &batch.rows[s][at[h]..at[h] + LANES + window - 1];
                            let mut v = load(row, 0);
                            for j in 1..window {
                                v = $add(v, load(row, j));
                            }
                            // Greater, or equal on a lower plane.
                            let b = $gt(v, best[h]) | ($eq(v, best[h]) & $lt(kv, plane[h]));
                            best[h] = $mov(best[h], b, v);
                            plane[h] = $mov(plane[h], b, kv);
                            // The sum's low half wraps exactly when it becomes
                            // smaller than `v`.
                            let lo = $add(sum_lo[h], v);
                            sum_hi[h] = $mask_add(sum_hi[h], $lt(lo, v), sum_hi[h], one);
                            sum_lo[h] = lo;
                            // A new best has not seen its other side yet; out
                            // of order, no neighbour is known.
                            let (before, prev_best) = if in_order {
                                (prev[h], $eq(plane[h], was_best))
                            } else {
                                (ones, 0)
                            };
                            left[h] = $mov(left[h], b, before);
                            let kept = $mov(right[h], prev_best, v);
                            right[h] = $mov(kept, b, ones);
                            prev[h] = v;
                            let bit = sub - x0 + LANES * h;
                            is_new_best |= ($eq(plane[h], kv) as u64) << bit;
                        }
                        if down {
                            std::mem::swap(&mut left, &mut right);
                        }
                        let src = load(batch.src[s], x0);
                        aif = _mm512_mask_mov_epi8(aif, is_new_best, src);
                    }
                    for h in 0..2 {
                        store(st.best, at[h], best[h]);
                        store(st.plane, at[h], plane[h]);
                        store(st.left, at[h], left[h]);
                        store(st.right, at[h], right[h]);
                        store(st.prev, at[h], prev[h]);
                        store(st.sum_lo, at[h], sum_lo[h]);
                        store(st.sum_hi, at[h], sum_hi[h]);
                    }
                }
                store(st.aif, x0, aif);
            }
        }
    };
}

select_kernel!(
    select_row_u16,
    u16,
    i16,
    _mm512_set1_epi16,
    _mm512_cmpgt_epu16_mask,
    _mm512_cmpeq_epu16_mask,
    _mm512_cmplt_epu16_mask,
    _mm512_mask_mov_epi16,
    _mm512_add_epi16,
    _mm512_mask_add_epi16
);

select_kernel!(
    select_row_u32,
    u32,
    i32,
    _mm512_set1_epi32,
    _mm512_cmpgt_epu32_mask,
    _mm512_cmpeq_epu32_mask,
    _mm512_cmplt_epu32_mask,
    _mm512_mask_mov_epi32,
    _mm512_add_epi32,
    _mm512_mask_add_epi32
);

/// The selection of one state row with u16 lanes, the area's horizontal sums
/// taken on the way.
#[target_feature(enable = "avx512f,avx512bw")]
pub(super) fn select_row16(st: StateRow<'_, u16>, batch: &BatchRow<'_, u16>) {
    // The window's width known at compile time, so that its sum unrolls.
    match batch.window {
        5 => select_row_u16::<5>(st, batch),
        3 => select_row_u16::<3>(st, batch),
        _ => select_row_u16::<0>(st, batch),
    }
}

/// The selection of one state row with u32 lanes, from the IQM itself
/// (`batch.window` 1: the area is summed ahead by [`super::kernel::area_sum_row`]).
#[target_feature(enable = "avx512f,avx512bw")]
pub(super) fn select_row32(st: StateRow<'_, u32>, batch: &BatchRow<'_, u32>) {
    debug_assert_eq!(batch.window, 1);
    select_row_u32::<1>(st, batch)
}
