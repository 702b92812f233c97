//! A row band's share of the sweep state and how a batch runs through it.

#![allow(clippy::needless_range_loop)]

#[cfg(target_arch = "x86_64")]
use super::avx512;
use super::engine::Slot;
use super::kernel::{area_sum_row, block, block_mut, disp_block, Geometry, BLOCK};
use super::lane::{Lane, Sample};
use super::output::Pix;
use super::select::{select_block, StateBlock};
use super::BATCH;
use crate::simd::{Level, Simd};
use crate::stack::Neighbour;

/// A row band's share of the sweep state, and its scratch rows.
pub(super) struct Band<L: Lane, P: Pix> {
    /// Image rows [y0, y1) owned by the band; state rows are `wp` wide.
    pub(super) y0: usize,
    pub(super) y1: usize,
    /// The best focus value so far and its plane (k*).
    pub(super) best: Vec<L>,
    pub(super) plane: Vec<L>,
    pub(super) aif: Vec<P>,
    pub(super) left: Vec<L>,
    pub(super) right: Vec<L>,
    pub(super) prev: Vec<L>,
    /// The focus sum over the sweep, `sum_hi · 2^BITS + sum_lo`.
    pub(super) sum_lo: Vec<L>,
    pub(super) sum_hi: Vec<L>,
    /// Per batch slot: a ring of the 2a+1 D rows around the current row.
    pub(super) ring: Vec<Vec<L>>,
    /// Per batch slot: the running vertical area sum of the current row,
    /// stored from offset a, with a columns of edge padding on either side
    /// (and a block more, [`Geometry::area_row`]).
    pub(super) vsum: Vec<Vec<L>>,
    /// Per batch slot, the IQM of the current row (`wp` wide).
    pub(super) iqm: Vec<L>,
    /// Partial sums for [`area_sum_row`].
    pub(super) area_scratch: Vec<Vec<L>>,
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
    pub(super) fn new(g: Geometry, y0: usize, y1: usize) -> Self {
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
    pub(super) fn lens(g: Geometry, rows: usize) -> (usize, usize, usize) {
        (rows * g.wp, (2 * g.a + 1) * g.wp, g.area_row())
    }

    /// Writes the initial state and scratch rows, unless done before.
    pub(super) fn ensure_state(&mut self, g: Geometry) {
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

    pub(super) fn reset(&mut self) {
        self.best.fill(L::default());
        self.plane.fill(L::UNKNOWN);
        self.sum_lo.fill(L::default());
        self.sum_hi.fill(L::default());
    }

    /// [`Band::process`] compiled for the vector extension the CPU has.
    pub(super) fn process_dispatch<S: Sample>(
        &mut self,
        simd: Simd,
        g: Geometry,
        slots: &[Slot<S>],
    ) {
        self.ensure_state(g);
        match simd.level() {
            Level::Baseline => self.process(g, slots),
            #[cfg(target_arch = "x86_64")]
            // SAFETY: a `Simd` of level Avx2 is only made on CPUs that report AVX2.
            Level::Avx2 => unsafe { self.process_avx2(g, slots) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: a `Simd` of level Avx512 is only made on CPUs that report AVX-512 F and BW.
            Level::Avx512 => unsafe { self.process_avx512(g, slots) },
        }
    }

    /// [`Band::process`] compiled for AVX-512, with its hand-written kernels.
    ///
    /// # Safety
    /// Only on CPUs that report AVX-512 F and BW.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx512bw,avx2")]
    pub(super) unsafe fn process_avx512<S: Sample>(&mut self, g: Geometry, slots: &[Slot<S>]) {
        // SAFETY: this function runs only on CPUs with AVX-512 F and BW.
        unsafe { self.process_rows(g, slots, true) }
    }

    /// [`Band::process`] compiled for AVX2.
    ///
    /// # Safety
    /// Only on CPUs that report AVX2.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn process_avx2<S: Sample>(&mut self, g: Geometry, slots: &[Slot<S>]) {
        self.process(g, slots)
    }

    /// The state block of lanes `at..at + BLOCK`.
    #[inline(always)]
    pub(super) fn state_block(&mut self, at: usize) -> StateBlock<'_, L, P> {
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
    pub(super) fn process<S: Sample>(&mut self, g: Geometry, slots: &[Slot<S>]) {
        // SAFETY: no AVX-512 asked for.
        unsafe { self.process_rows(g, slots, false) }
    }

    /// [`Band::process`], with the hand-written AVX-512 kernels where
    /// `avx512` is set and they apply ([`Band::avx512_applies`]).
    ///
    /// # Safety
    /// `avx512` only on a CPU that reports AVX-512 F and BW.
    #[inline(always)]
    pub(super) unsafe fn process_rows<S: Sample>(
        &mut self,
        g: Geometry,
        slots: &[Slot<S>],
        avx512: bool,
    ) {
        // A batch with a warped frame's cover runs a copy of its own, so
        // that the plain path's loop stays as it was (it measured 8 % slower
        // with the cover's test in it).
        // SAFETY: the caller's contract.
        unsafe {
            if slots.iter().any(|s| !s.cover.is_empty()) {
                self.rows_covered::<S, true>(g, slots, avx512)
            } else {
                self.rows_covered::<S, false>(g, slots, avx512)
            }
        }
    }

    /// [`Band::process_rows`]; `COVER`: some frame of the batch has a cover.
    ///
    /// # Safety
    /// `avx512` only on a CPU that reports AVX-512 F and BW.
    #[inline(always)]
    unsafe fn rows_covered<S: Sample, const COVER: bool>(
        &mut self,
        g: Geometry,
        slots: &[Slot<S>],
        avx512: bool,
    ) {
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
                if COVER && !slot.cover.is_empty() {
                    uncover(&mut iqm_row[..g.w], slot.cover[y]);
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

/// A warped frame's focus row outside its covered span `[x0, x1)` set to 0
/// (docs/design.md, "Exact semantics", Coverage); out of line, so that the
/// plain path's loop stays as it was.
#[cold]
#[inline(never)]
fn uncover<L: Lane>(row: &mut [L], [x0, x1]: [u32; 2]) {
    let (x0, x1) = (x0 as usize, (x1 as usize).max(x0 as usize));
    row[..x0].fill(L::default());
    row[x1..].fill(L::default());
}

impl<L: Lane, P: Pix> Band<L, P> {
    /// Whether the hand-written AVX-512 kernels are written for this engine and
    /// batch: 8-bit grey samples and AIF, the IQM, frames that cover every
    /// pixel.
    pub(super) fn avx512_applies<S: Sample>(slots: &[Slot<S>]) -> bool {
        let one_byte = std::mem::size_of::<S>() == 1 && std::mem::size_of::<P>() == 1;
        let iqm_grey = slots
            .iter()
            .all(|s| s.rgb.is_empty() && s.map.is_empty() && s.cover.is_empty());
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
    pub(super) unsafe fn select_row_avx512<S: Sample>(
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
}
