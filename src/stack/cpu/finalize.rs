//! The finalisation of a band's state into the outputs.

#![allow(clippy::needless_range_loop)]

use super::band::Band;
use super::kernel::{block, block_mut, Geometry, BLOCK};
use super::lane::Lane;
use super::output::{OutputsMut, Pix};
use crate::simd::{Level, Simd};
use crate::stack::{
    depth_and_confidence, fast_ln, height_by_recip, peak_offset_from_logs, refined_offset,
    SweepParams, UNKNOWN,
};

impl<L: Lane, P: Pix> Band<L, P> {
    /// [`Band::finalize`] compiled for the vector extension the CPU has.
    pub(super) fn finalize_dispatch(
        &self,
        simd: Simd,
        g: Geometry,
        p: &SweepParams,
        recip: u64,
        o: &mut OutputsMut<'_, P>,
    ) {
        match simd.level() {
            Level::Baseline => self.finalize(g, p, recip, o),
            #[cfg(target_arch = "x86_64")]
            // SAFETY: a `Simd` of level Avx2 is only made on CPUs that report AVX2.
            Level::Avx2 => unsafe { self.finalize_avx2(g, p, recip, o) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: a `Simd` of level Avx512 is only made on CPUs that report AVX-512 F and BW.
            Level::Avx512 => unsafe { self.finalize_avx512(g, p, recip, o) },
        }
    }

    /// [`Band::finalize`] compiled for AVX-512.
    ///
    /// # Safety
    /// Only on CPUs that report AVX-512 F and BW.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx512bw,avx2")]
    pub(super) unsafe fn finalize_avx512(
        &self,
        g: Geometry,
        p: &SweepParams,
        recip: u64,
        o: &mut OutputsMut<'_, P>,
    ) {
        self.finalize(g, p, recip, o)
    }

    /// [`Band::finalize`] compiled for AVX2.
    ///
    /// # Safety
    /// Only on CPUs that report AVX2.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn finalize_avx2(
        &self,
        g: Geometry,
        p: &SweepParams,
        recip: u64,
        o: &mut OutputsMut<'_, P>,
    ) {
        self.finalize(g, p, recip, o)
    }

    /// Finalises the band's pixels ([`crate::stack::finalize_pixel`]) into `o`, the band's
    /// rows of the outputs, one register block at a time: the float work
    /// (three logarithms and the divisions) runs in vector lanes.
    #[inline(always)]
    pub(super) fn finalize(
        &self,
        g: Geometry,
        p: &SweepParams,
        recip: u64,
        o: &mut OutputsMut<'_, P>,
    ) {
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
pub(super) struct FinalState<'a, L> {
    pub(super) best: &'a [L; BLOCK],
    pub(super) plane: &'a [L; BLOCK],
    pub(super) left: &'a [L; BLOCK],
    pub(super) right: &'a [L; BLOCK],
    pub(super) sum_lo: &'a [L; BLOCK],
    pub(super) sum_hi: &'a [L; BLOCK],
}

/// One block of the outputs [`finalize_block`] writes.
pub(super) struct FinalBlock<'a> {
    pub(super) index: &'a mut [u16; BLOCK],
    pub(super) height: &'a mut [u8; BLOCK],
    pub(super) peak: &'a mut [u32; BLOCK],
    pub(super) depth: &'a mut [f32; BLOCK],
    pub(super) confidence: &'a mut [f32; BLOCK],
}

/// [`crate::stack::finalize_pixel`] over one block: the same steps, in one loop
/// over the lanes with no scratch to clear, so that it vectorises whole.
#[inline(always)]
pub(super) fn finalize_block<L: Lane>(
    p: &SweepParams,
    recip: u64,
    st: &FinalState<'_, L>,
    o: FinalBlock<'_>,
) {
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
