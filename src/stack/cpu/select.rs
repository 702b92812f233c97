//! The running max-focus selection of one frame over one block.

#![allow(clippy::needless_range_loop)]

use super::kernel::BLOCK;
use super::lane::{Lane, Widen};
use super::output::Pix;
use crate::stack::Neighbour;

pub(super) struct StateBlock<'a, L: Lane, P> {
    pub(super) best: &'a mut [L; BLOCK],
    pub(super) plane: &'a mut [L; BLOCK],
    pub(super) aif: &'a mut [P; BLOCK],
    pub(super) left: &'a mut [L; BLOCK],
    pub(super) right: &'a mut [L; BLOCK],
    pub(super) prev: &'a mut [L; BLOCK],
    pub(super) sum_lo: &'a mut [L; BLOCK],
    pub(super) sum_hi: &'a mut [L; BLOCK],
}

/// `if m { a } else { b }` for lanes, with `m` all ones or all zeros.
#[inline(always)]
pub(super) fn pick<L: Lane>(m: L, a: L, b: L) -> L {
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
pub(super) fn select_block<L: Lane, P: Pix, Q: Widen>(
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
