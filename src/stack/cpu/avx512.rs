//! The two hot loops of the 8-bit grey engine with u16 lanes (Gray8 with the
//! paper's radii, the benchmark case), hand-written for AVX-512BW: D of paper
//! A Eq. (1) for r = 1, and the running max-focus selection.
//!
//! Why by hand, when the rest of the engine is left to the autovectoriser:
//! - D: LLVM takes `u8::abs_diff` byte-wide in half registers and widens each
//!   of the eight differences before adding (about 80 operations per 64
//!   pixels); widening the nine samples once and taking `|c − n|` as
//!   `vpsubw` + `vpabsw` is about 46, and LLVM narrows any portable spelling
//!   of that back to bytes.
//! - The selection: [`super::select_block`] is the same selection for the
//!   autovectoriser, and LLVM keeps its state in memory, one frame at a time,
//!   blending with masked stores. Run over a whole batch per block, those
//!   masked stores are read back at once, and the store forwarding they
//!   defeat costs more than the batching saves. Here the block's state (best
//!   value, k*, both neighbours, the previous value, the focus sum) lives in
//!   15 zmm registers for the whole batch: loaded and stored once per batch
//!   instead of once per frame.
//!
//! Both are bit-identical to the portable paths; the proptests check them
//! against the reference like every other path (`ALLFOCUS_SIMD=avx2` selects
//! the portable code on an AVX-512 machine).

use std::arch::x86_64::*;

use super::{BATCH, BLOCK};
use crate::stack::Neighbour;

/// One row of a band's sweep state, `wp` lanes wide.
pub(super) struct StateRow<'a> {
    pub best: &'a mut [u16],
    pub plane: &'a mut [u16],
    pub aif: &'a mut [u8],
    pub left: &'a mut [u16],
    pub right: &'a mut [u16],
    pub prev: &'a mut [u16],
    pub sum_lo: &'a mut [u16],
    pub sum_hi: &'a mut [u16],
}

/// The batch's frames at one row: the vertical area sums their IQM is the
/// horizontal `window`-wide sum of (`wp + window − 1` lanes, edge-clamped),
/// their samples, planes and neighbours.
pub(super) struct BatchRow<'a> {
    pub n: usize,
    pub window: usize,
    pub vsum: [&'a [u16]; BATCH],
    pub src: [&'a [u8]; BATCH],
    pub plane: [u32; BATCH],
    pub nb: [Neighbour; BATCH],
}

/// Lanes per zmm register of u16.
const HALF: usize = BLOCK / 2;

#[inline]
#[target_feature(enable = "avx512f,avx512bw")]
fn load16(s: &[u16], at: usize) -> __m512i {
    let s = &s[at..at + HALF];
    // SAFETY: `s` holds 32 u16, 64 bytes; the load is unaligned.
    unsafe { _mm512_loadu_si512(s.as_ptr().cast()) }
}

#[inline]
#[target_feature(enable = "avx512f,avx512bw")]
fn store16(s: &mut [u16], at: usize, v: __m512i) {
    let s = &mut s[at..at + HALF];
    // SAFETY: as in `load16`.
    unsafe { _mm512_storeu_si512(s.as_mut_ptr().cast(), v) }
}

#[inline]
#[target_feature(enable = "avx512f,avx512bw")]
fn load8(s: &[u8], at: usize) -> __m512i {
    let s = &s[at..at + BLOCK];
    // SAFETY: `s` holds 64 bytes; the load is unaligned.
    unsafe { _mm512_loadu_si512(s.as_ptr().cast()) }
}

#[inline]
#[target_feature(enable = "avx512f,avx512bw")]
fn store8(s: &mut [u8], at: usize, v: __m512i) {
    let s = &mut s[at..at + BLOCK];
    // SAFETY: as in `load8`.
    unsafe { _mm512_storeu_si512(s.as_mut_ptr().cast(), v) }
}

/// [`super::area_sum_row`] and [`super::select_block`] for every frame of
/// `batch`, over one state row; bit-identical to running them frame by frame.
#[target_feature(enable = "avx512f,avx512bw")]
pub(super) fn select_row(st: StateRow<'_>, batch: &BatchRow<'_>) {
    // The window's width known at compile time, so that its sum unrolls.
    match batch.window {
        5 => select_row_w::<5>(st, batch),
        3 => select_row_w::<3>(st, batch),
        _ => select_row_w::<0>(st, batch),
    }
}

/// [`select_row`] for a window `W` wide, or `batch.window` wide where `W` is 0.
#[inline]
#[target_feature(enable = "avx512f,avx512bw")]
fn select_row_w<const W: usize>(st: StateRow<'_>, batch: &BatchRow<'_>) {
    let window = if W > 0 { W } else { batch.window };
    let wp = st.best.len();
    let ones = _mm512_set1_epi16(-1);
    let one = _mm512_set1_epi16(1);
    for x0 in (0..wp).step_by(BLOCK) {
        let at = [x0, x0 + HALF];
        let pair = |s: &[u16]| [load16(s, at[0]), load16(s, at[1])];
        let (mut best, mut plane) = (pair(st.best), pair(st.plane));
        let (mut left, mut right, mut prev) = (pair(st.left), pair(st.right), pair(st.prev));
        let (mut sum_lo, mut sum_hi) = (pair(st.sum_lo), pair(st.sum_hi));
        let mut aif = load8(st.aif, x0);
        for s in 0..batch.n {
            let (k, nb) = (batch.plane[s], batch.nb[s]);
            let kv = _mm512_set1_epi16(k as u16 as i16);
            // The best plane before this frame was the previous frame's (k ∓ 1).
            let was_best = match nb {
                Neighbour::Below => k.wrapping_sub(1),
                Neighbour::Above => k.wrapping_add(1),
                Neighbour::None => u32::MAX,
            };
            let was_best = _mm512_set1_epi16(was_best as u16 as i16);
            let in_order = nb != Neighbour::None;
            // `left` is the neighbour the previous frame was, `right` the one
            // this frame becomes while the best plane stays the previous one:
            // swapped around a down-sweep's frame (register renames).
            let down = nb == Neighbour::Above;
            if down {
                std::mem::swap(&mut left, &mut right);
            }
            let mut is_new_best = 0u64;
            for h in 0..2 {
                // The IQM: the horizontal half of the separable area sum.
                let vsum = &batch.vsum[s][at[h]..at[h] + HALF + window - 1];
                let mut v = load16(vsum, 0);
                for j in 1..window {
                    v = _mm512_add_epi16(v, load16(vsum, j));
                }
                // Greater, or equal on a lower plane.
                let b = _mm512_cmpgt_epu16_mask(v, best[h])
                    | (_mm512_cmpeq_epu16_mask(v, best[h]) & _mm512_cmplt_epu16_mask(kv, plane[h]));
                best[h] = _mm512_mask_mov_epi16(best[h], b, v);
                plane[h] = _mm512_mask_mov_epi16(plane[h], b, kv);
                // The sum's low half wraps exactly when it becomes smaller than `v`.
                let lo = _mm512_add_epi16(sum_lo[h], v);
                let carry = _mm512_cmplt_epu16_mask(lo, v);
                sum_hi[h] = _mm512_mask_add_epi16(sum_hi[h], carry, sum_hi[h], one);
                sum_lo[h] = lo;
                // A new best has not seen its other side yet; out of order, no
                // neighbour is known.
                let (before, prev_best) = if in_order {
                    (prev[h], _mm512_cmpeq_epu16_mask(plane[h], was_best))
                } else {
                    (ones, 0)
                };
                left[h] = _mm512_mask_mov_epi16(left[h], b, before);
                let kept = _mm512_mask_mov_epi16(right[h], prev_best, v);
                right[h] = _mm512_mask_mov_epi16(kept, b, ones);
                prev[h] = v;
                is_new_best |= (_mm512_cmpeq_epu16_mask(plane[h], kv) as u64) << (HALF * h);
            }
            if down {
                std::mem::swap(&mut left, &mut right);
            }
            aif = _mm512_mask_mov_epi8(aif, is_new_best, load8(batch.src[s], x0));
        }
        for h in 0..2 {
            store16(st.best, at[h], best[h]);
            store16(st.plane, at[h], plane[h]);
            store16(st.left, at[h], left[h]);
            store16(st.right, at[h], right[h]);
            store16(st.prev, at[h], prev[h]);
            store16(st.sum_lo, at[h], sum_lo[h]);
            store16(st.sum_hi, at[h], sum_hi[h]);
        }
        store8(st.aif, x0, aif);
    }
}

/// One D row entering the running vertical area sum, for r = 1 (the CPU twin
/// of `iqm.wgsl`'s inner sum, like [`super::disp_block`]): with `rows` the
/// padded sample rows y−1, y, y+1 (clamped), `d = Σ |I(x,y) − I(x+p,y+q)|`
/// over the 3×3 neighbourhood, then `vs += d − ring` (`− ring` only where
/// `leaving`) and `ring = d`, for every lane of `vs`.
///
/// The eight differences are taken on bytes, 64 pixels at a time, and summed
/// in pairs into 16 bits by `vpmaddubsw` on the pairs interleaved (`vpunpck*bw`
/// works within 128-bit lanes, so the sums come out in two registers of
/// interleaved quarters, put back in pixel order by one `vpermt2q` each).
#[target_feature(enable = "avx512f,avx512bw")]
pub(super) fn disp_row_r1(rows: [&[u8]; 3], ring: &mut [u16], vs: &mut [u16], leaving: bool) {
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
    let first = _mm512_set_epi64(11, 10, 3, 2, 9, 8, 1, 0);
    let second = _mm512_set_epi64(15, 14, 7, 6, 13, 12, 5, 4);
    for x0 in (0..vs.len()).step_by(BLOCK) {
        let c = load8(rows[1], x0 + 1);
        let mut diff = [_mm512_setzero_si512(); 8];
        for (d, &(q, p)) in diff.iter_mut().zip(&NEIGHBOURS) {
            let n = load8(rows[q], x0 + p);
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
            let at = x0 + HALF * h;
            let mut v = _mm512_add_epi16(load16(vs, at), d);
            if leaving {
                v = _mm512_sub_epi16(v, load16(ring, at));
            }
            store16(vs, at, v);
            store16(ring, at, d);
        }
    }
}
