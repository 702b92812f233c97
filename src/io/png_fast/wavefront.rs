//! Undoing the filters of 32 rows of one byte per pixel at once, with AVX2.
//!
//! Each byte of a Sub, Avg or Paeth row needs the byte to its left, already
//! undone: a row is a serial chain. Row `i` also needs row `i − 1` (the bytes
//! above and above-left), so 32 rows can run side by side when each runs one
//! column behind the row above: at step `t`, lane `i` (row `i`) undoes column
//! `t − i`. Its left byte is its own result of step `t − 1`; the byte above is
//! lane `i − 1`'s result of step `t − 1` (the same vector, moved up one lane);
//! the byte above-left is the "above" of step `t − 1`. One step is one chain
//! of about 15 vector operations for 32 bytes, against 4 bytes for the
//! scalar path's four interleaved rows.
//!
//! The filtered bytes reach the lanes by a 16×16 byte transpose of loads
//! that start one byte earlier for every row (the skew), and go back the same
//! way into a padded buffer, whose rows are then copied out. Each lane picks
//! its own row's predictor (None, Sub, Up, Avg, Paeth) by mask, so any mix of
//! filters works. Lanes ahead of their row's first column produce 0 (the left
//! and above-left bytes of column 0); lanes past their row's end produce
//! bytes nobody reads.

use std::arch::x86_64::*;

use crate::simd::{Level, Simd};

/// Rows undone together.
pub const ROWS: usize = 32;
/// Bytes the loads read past the last filtered row of a group.
pub const SLACK: usize = 16;

/// Undoes rows `0..ROWS` of `raw` (rows of `1 + w` bytes, each led by its
/// filter type) into `out` (rows of `w` bytes), the row above being `prev`
/// (zeros above the image). `false`, with nothing written, when a filter
/// type is above 4, `raw` lacks [`SLACK`] bytes after the group, or `simd`
/// (from [`crate::simd::simd_level`]) has no AVX2.
pub fn unfilter(
    raw: &[u8],
    prev: &[u8],
    out: &mut [u8],
    scratch: &mut Vec<u8>,
    simd: Simd,
) -> bool {
    let w = prev.len();
    let stride = w + 1;
    if w == 0 || raw.len() < ROWS * stride + SLACK || out.len() < ROWS * w {
        return false;
    }
    let kinds: [u8; ROWS] = std::array::from_fn(|i| raw[i * stride]);
    if kinds.iter().any(|&k| k > 4) || simd.level() == Level::Baseline {
        return false;
    }
    // SAFETY: `simd` has AVX2 (a `Simd` above the baseline is only made on
    // CPUs that have AVX2); the lengths were checked above.
    unsafe { unfilter_avx2(raw, prev, out, &kinds, scratch) };
    true
}

/// The padded output rows: lane `i` stores its 16 bytes of a block at
/// `PAD + t0 − i`, from 1 to `PAD + w + 47 − i`.
const PAD: usize = 32;

/// # Safety
/// `raw` holds `ROWS` rows of `1 + w` bytes and [`SLACK`] more, `out` `ROWS`
/// rows of `w`; the caller checked both.
#[target_feature(enable = "avx2")]
unsafe fn unfilter_avx2(
    raw: &[u8],
    prev: &[u8],
    out: &mut [u8],
    kinds: &[u8; ROWS],
    tmp: &mut Vec<u8>,
) {
    let w = prev.len();
    let stride = w + 1;
    // Steps until the last lane has undone its last column.
    let steps = w + ROWS - 1;
    let blocks = steps.div_ceil(16);
    let tw = PAD + blocks * 16 + 16;
    // Every byte of the rows copied out is stored below: no zeroing but
    // `above`'s tail.
    tmp.resize(ROWS * tw + tw, 0);
    let (tmp, above) = tmp.split_at_mut(ROWS * tw);
    above[..w].copy_from_slice(prev);
    above[w..].fill(0);

    let lane_masks = |kind: u8| -> [__m256i; 2] {
        let m: [i16; ROWS] = std::array::from_fn(|i| if kinds[i] == kind { -1 } else { 0 });
        lanes(&m)
    };
    let (sub, up, avg, paeth) = (lane_masks(1), lane_masks(2), lane_masks(3), lane_masks(4));
    let lane: [i16; ROWS] = std::array::from_fn(|i| i as i16);
    let lane_index = lanes(&lane);
    // Opaque to the optimiser: knowing it, LLVM narrows `(f + pred) & 0xff`
    // to a byte add between a pack and a widening, 6 cycles longer on the
    // step's chain.
    let byte = _mm256_set1_epi16(std::hint::black_box(0xff));

    // Results of the last step (o) and the bytes above of the last step (p),
    // lanes 0–15 and 16–31.
    let zero = _mm256_setzero_si256();
    let (mut o, mut p) = ([zero; 2], [zero; 2]);
    // Row i's bytes from column t0 − i (≥ −31: inside the rows above, or
    // the filter byte); at most SLACK bytes past the last row.
    let raw_at = |i: usize, t0: usize| unsafe { raw.as_ptr().add(i * stride + 1 + t0 - i) };
    for block in 0..blocks {
        let t0 = block * 16;
        let mut cols = [[_mm_setzero_si128(); 16]; 2];
        for (half, cols) in cols.iter_mut().enumerate() {
            let rows: [__m128i; 16] = std::array::from_fn(|i| {
                // SAFETY: see `raw_at`; the load is unaligned.
                unsafe { _mm_loadu_si128(raw_at(16 * half + i, t0) as *const __m128i) }
            });
            *cols = transpose16(rows);
        }
        let mut done = [[_mm_setzero_si128(); 16]; 2];
        for j in 0..16 {
            let t = t0 + j;
            let f = [
                _mm256_cvtepu8_epi16(cols[0][j]),
                _mm256_cvtepu8_epi16(cols[1][j]),
            ];
            let top = _mm256_set1_epi16(above[t] as i16);
            // Moved up one lane: lane 0 takes the row above the group, lane
            // 16 lane 15.
            let b = [
                _mm256_alignr_epi8::<14>(o[0], _mm256_permute2x128_si256::<0x21>(top, o[0])),
                _mm256_alignr_epi8::<14>(o[1], _mm256_permute2x128_si256::<0x21>(o[0], o[1])),
            ];
            let mut x = [zero; 2];
            for h in 0..2 {
                let (a, b, c) = (o[h], b[h], p[h]);
                let sum = _mm256_add_epi16(a, b);
                // Paeth in stb_image's form, as `super::predict`.
                let thresh = _mm256_sub_epi16(_mm256_add_epi16(c, _mm256_add_epi16(c, c)), sum);
                let (lo, hi) = (_mm256_min_epi16(a, b), _mm256_max_epi16(a, b));
                let t_0 = _mm256_blendv_epi8(lo, c, _mm256_cmpgt_epi16(hi, thresh));
                let pae = _mm256_blendv_epi8(hi, t_0, _mm256_cmpgt_epi16(thresh, lo));
                let pred = _mm256_or_si256(
                    _mm256_or_si256(
                        _mm256_and_si256(pae, paeth[h]),
                        _mm256_and_si256(_mm256_srli_epi16::<1>(sum), avg[h]),
                    ),
                    _mm256_or_si256(_mm256_and_si256(b, up[h]), _mm256_and_si256(a, sub[h])),
                );
                let mut v = _mm256_and_si256(_mm256_add_epi16(f[h], pred), byte);
                if t < ROWS - 1 {
                    // Lanes before their row's first column: 0.
                    let ahead = _mm256_cmpgt_epi16(lane_index[h], _mm256_set1_epi16(t as i16));
                    v = _mm256_andnot_si256(ahead, v);
                }
                x[h] = v;
            }
            o = x;
            p = b;
            // Lanes 0–15 in the low half, 16–31 in the high half.
            let packed = _mm256_permute4x64_epi64::<0xd8>(_mm256_packus_epi16(x[0], x[1]));
            done[0][j] = _mm256_castsi256_si128(packed);
            done[1][j] = _mm256_extracti128_si256::<1>(packed);
        }
        for (half, done) in done.iter().enumerate() {
            let rows = transpose16(*done);
            for (k, r) in rows.iter().enumerate() {
                let i = 16 * half + k;
                let at = &mut tmp[i * tw + PAD + t0 - i..][..16];
                // SAFETY: `at` holds 16 bytes; the store is unaligned.
                unsafe { _mm_storeu_si128(at.as_mut_ptr() as *mut __m128i, *r) };
            }
        }
    }
    for (i, row) in out.chunks_exact_mut(w).take(ROWS).enumerate() {
        row.copy_from_slice(&tmp[i * tw + PAD..][..w]);
    }
}

/// The 16 lanes of `v[0..16]` and `v[16..32]`.
#[inline]
#[target_feature(enable = "avx2")]
fn lanes(v: &[i16; ROWS]) -> [__m256i; 2] {
    // SAFETY: each half holds 32 bytes; the loads are unaligned.
    unsafe {
        [
            _mm256_loadu_si256(v.as_ptr() as *const __m256i),
            _mm256_loadu_si256(v[16..].as_ptr() as *const __m256i),
        ]
    }
}

/// The transpose of 16 rows of 16 bytes: four rounds of interleaving row
/// `k` with row `k + 8`.
#[inline]
#[target_feature(enable = "avx2")]
fn transpose16(mut a: [__m128i; 16]) -> [__m128i; 16] {
    for _ in 0..4 {
        let mut b = [_mm_setzero_si128(); 16];
        for k in 0..8 {
            b[2 * k] = _mm_unpacklo_epi8(a[k], a[k + 8]);
            b[2 * k + 1] = _mm_unpackhi_epi8(a[k], a[k + 8]);
        }
        a = b;
    }
    a
}
