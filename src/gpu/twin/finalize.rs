//! The CPU twin of `shaders/finalize.wgsl`.

// Index loops on purpose: they read like the WGSL beside them.
#![allow(clippy::needless_range_loop)]

use crate::gpu::layout::*;
use crate::stack::{finalize_pixel, SweepParams};

/// Twin of `finalize.wgsl` `main` at invocation (qx, row); the per-pixel
/// formulas are [`finalize_pixel`] itself.
pub fn finalize_invocation(
    p: &SweepParams,
    band: &BandParams,
    state: &[[u32; 4]],
    out: &mut [[u32; 4]],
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
        let plane = 0xFFFF - state[at(F_BEST_INV)][j];
        let best_iqm = state[at(F_BEST_IQM)][j];
        let f = finalize_pixel(
            p,
            plane,
            best_iqm,
            state[at(F_LEFT)][j],
            state[at(F_RIGHT)][j],
            state[at(F_SUM_LO)][j],
            state[at(F_SUM_HI)][j],
        );
        out[at(O_META)][j] = plane | (f.height as u32) << 16;
        out[at(O_PEAK)][j] = best_iqm;
        out[at(O_DEPTH)][j] = f.depth_um.to_bits();
        out[at(O_CONF)][j] = f.confidence.to_bits();
        out[at(O_AIF)][j] = state[at(F_AIF)][j];
    }
}
