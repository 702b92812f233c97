//! The row kernels: D of paper A Eq. (1) in register blocks and the
//! horizontal half of the separable area sum.

#![allow(clippy::needless_range_loop)]

use super::lane::{Lane, Sample};

/// Width of the register blocks every row loop works in. Rows are padded to
/// a multiple of it, so no loop has a scalar tail; padded columns hold values
/// that are computed but never output.
pub(super) const BLOCK: usize = 64;

/// The geometry every band shares.
#[derive(Clone, Copy)]
pub(super) struct Geometry {
    pub(super) w: usize,
    pub(super) h: usize,
    pub(super) r: usize,
    pub(super) a: usize,
    /// `w` rounded up to a multiple of [`BLOCK`].
    pub(super) wp: usize,
}

impl Geometry {
    /// Width of a padded sample row: r columns left, `wp − w + r` right.
    pub(super) fn pw(&self) -> usize {
        self.wp + 2 * self.r
    }
    /// Length of a vertical-sum row and of the area sum's scratch rows: the
    /// `wp` columns, a of edge padding on either side, and one more block
    /// for the area sum's whole-block passes ([`area_sum_row`]).
    pub(super) fn area_row(&self) -> usize {
        self.wp + 2 * self.a + BLOCK
    }
    pub(super) fn clamp_row(&self, y: isize) -> usize {
        y.clamp(0, self.h as isize - 1) as usize
    }
}

pub(super) fn block<T, const B: usize>(s: &[T], at: usize) -> &[T; B] {
    s[at..at + B]
        .try_into()
        .expect("rows are padded to whole blocks")
}

pub(super) fn block_mut<T, const B: usize>(s: &mut [T], at: usize) -> &mut [T; B] {
    (&mut s[at..at + B])
        .try_into()
        .expect("rows are padded to whole blocks")
}

/// D of paper A Eq. (1) for one block of a row: `Σ |I(x,y) − I(x+p, y+q)|` over
/// the (2r+1)² neighbourhood, for x in x0..x0+BLOCK. `rows[q]` are the padded
/// sample rows y−r…y+r (clamped).
#[inline(always)]
pub(super) fn disp_block<S: Sample, L: Lane>(rows: &[&[S]], r: usize, x0: usize) -> [L; BLOCK] {
    match r {
        // The paper's radius, unrolled so that the accumulator stays in registers.
        1 => disp_block_r::<S, L, 1>(rows, x0),
        _ => disp_block_r::<S, L, 0>(rows, x0),
    }
}

/// [`disp_block`] for a radius known at compile time (`R` ≥ 1), or given by
/// the number of rows (`R` = 0).
#[inline(always)]
pub(super) fn disp_block_r<S: Sample, L: Lane, const R: usize>(
    rows: &[&[S]],
    x0: usize,
) -> [L; BLOCK] {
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
pub(super) fn area_sum_row<L: Lane>(v: &[L], a: usize, scratch: &mut [Vec<L>], out: &mut [L]) {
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
