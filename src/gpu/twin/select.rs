//! The CPU twin of `shaders/select.wgsl`.

// Index loops on purpose: they read like the WGSL beside them.
#![allow(clippy::needless_range_loop)]

use crate::gpu::layout::*;
use crate::stack::{SweepParams, UNKNOWN};

/// Twin of `select.wgsl` `pixel`.
pub(super) fn pixel(
    p: &SweepParams,
    band: &BandParams,
    frames: &[u32],
    slot: u32,
    x: u32,
    y: u32,
) -> u32 {
    let bpp = bytes_per_pixel_code(p.format);
    let base = slot * band.slot_words + (y - band.py0) * band.row_words;
    let mut v = 0u32;
    for i in 0..bpp {
        let b = x * bpp + i;
        v |= ((frames[(base + (b >> 2)) as usize] >> (8 * (b & 3))) & 0xff) << (8 * i);
    }
    v
}

/// Twin of `select.wgsl` `load_iqm`.
pub(super) fn load_iqm(
    band: &BandParams,
    narrow: bool,
    iqm: &[u32],
    slot: u32,
    q: u32,
) -> [u32; 4] {
    let base = (slot * band.iqm_words) as usize;
    let q = q as usize;
    if narrow {
        let (lo, hi) = (iqm[base + 2 * q], iqm[base + 2 * q + 1]);
        return [lo & 0xffff, lo >> 16, hi & 0xffff, hi >> 16];
    }
    std::array::from_fn(|j| iqm[base + 4 * q + j])
}

/// Twin of `select.wgsl` `main` at invocation (qx, row).
#[allow(clippy::too_many_arguments)]
pub fn select_invocation(
    p: &SweepParams,
    band: &BandParams,
    narrow: bool,
    batch: &BatchParams,
    frames: &[u32],
    iqm: &[u32],
    state: &mut [[u32; 4]],
    cover: &[[u32; 2]],
    qx: u32,
    row: u32,
) {
    let qpr = band.stride / 4;
    if qx >= qpr || row >= band.rows {
        return;
    }
    let n = band.rows * qpr;
    let q = row * qpr + qx;
    let at = |f: u32| (f * n + q) as usize;
    for j in 0..4 {
        let mut best_iqm = state[at(F_BEST_IQM)][j];
        let mut best_inv = state[at(F_BEST_INV)][j];
        let mut sum_lo = state[at(F_SUM_LO)][j];
        let mut sum_hi = state[at(F_SUM_HI)][j];
        let mut left = state[at(F_LEFT)][j];
        let mut right = state[at(F_RIGHT)][j];
        let mut prev = state[at(F_PREV)][j];
        let mut won = NO_SLOT;
        for f in 0..BATCH as u32 {
            let fp = batch.frames[f as usize];
            let [x0, x1] = cover[(fp.slot * band.rows + row) as usize];
            let x = qx * 4 + j as u32;
            let inside = x >= x0 && x < x1;
            let v = if inside {
                load_iqm(band, narrow, iqm, fp.slot, q)[j]
            } else {
                0
            };
            let inv = fp.inv_plane;
            let active = f < batch.count;
            let better = (v > best_iqm || (v == best_iqm && inv > best_inv)) && active;
            let below = fp.neighbour == 0 && active;
            let above = fp.neighbour == 1 && active;
            let left_if_better = if below { prev } else { UNKNOWN };
            let right_if_better = if above { prev } else { UNKNOWN };
            let left_else = if best_inv == inv.wrapping_sub(1) && above {
                v
            } else {
                left
            };
            let right_else = if best_inv == inv.wrapping_add(1) && below {
                v
            } else {
                right
            };
            left = if better { left_if_better } else { left_else };
            right = if better { right_if_better } else { right_else };
            if better {
                best_iqm = v;
                best_inv = inv;
                won = fp.slot;
            }
            let add = if active { v } else { 0 };
            prev = if active { v } else { prev };
            let lo = sum_lo.wrapping_add(add);
            sum_hi = sum_hi.wrapping_add((lo < add) as u32);
            sum_lo = lo;
        }
        if won != NO_SLOT {
            state[at(F_AIF)][j] = pixel(p, band, frames, won, qx * 4 + j as u32, band.y0 + row);
        }
        state[at(F_BEST_IQM)][j] = best_iqm;
        state[at(F_BEST_INV)][j] = best_inv;
        state[at(F_SUM_LO)][j] = sum_lo;
        state[at(F_SUM_HI)][j] = sum_hi;
        state[at(F_LEFT)][j] = left;
        state[at(F_RIGHT)][j] = right;
        state[at(F_PREV)][j] = prev;
    }
}
