//! CPU twins of the four shaders, written loop for loop like the WGSL so the
//! two can be read side by side, on the same parameter structs
//! ([`SweepParams`], [`BandParams`], [`BatchParams`]) and the same buffer
//! layout ([`super::layout`]). [`TwinStacker`] runs the whole GPU algorithm
//! (bands, halos, quads, batches) on the CPU; unit tests check it against the
//! CPU engine, so a layout bug shows up without a GPU.

// Index loops on purpose: they read like the WGSL beside them.
#![allow(clippy::needless_range_loop)]

use super::layout::*;
use crate::error::Result;
use crate::frame::FrameView;
use crate::stack::{
    finalize_pixel, Neighbour, StackConfig, StackResult, SweepEngine, SweepParams, UNKNOWN,
};

const MAX_WR: usize = 17;
const MAX_WC: usize = 52;
const MAX_DC: usize = 36;
const MAX_WORDS: usize = 40;
const MAX_RING: usize = 33;

fn byte_of(word: u32, b: i32) -> u32 {
    (word >> (8 * (b & 3) as u32)) & 0xff
}

/// The registers of one `iqm.wgsl` invocation.
struct IqmInvocation<'a> {
    p: &'a SweepParams,
    band: &'a BandParams,
    frame: &'a [u32],
    qx: u32,
    win: [[u32; MAX_WC]; MAX_WR],
}

impl IqmInvocation<'_> {
    fn load_row(&mut self, t: usize, y: u32) {
        let (r, a) = (self.p.dispersion_radius, self.p.area_radius);
        let bpp = bytes_per_pixel_code(self.p.format) as i32;
        let h = (a + r) as i32;
        let wc = (4 + 2 * (a + r)) as usize;
        let kmin = (-bpp * h) >> 2;
        let kmax = (bpp * (4 + h) - 1) >> 2;
        let base = (y - self.band.py0) * self.band.row_words;
        let mut words = [0u32; MAX_WORDS];
        for k in kmin..=kmax {
            let wi = (self.qx as i32 * bpp + k).clamp(0, self.band.row_words as i32 - 1);
            words[(k - kmin) as usize] = self.frame[(base + wi as u32) as usize];
        }
        for o in 0..wc {
            let b = bpp * (o as i32 - h) - 4 * kmin;
            let b0 = byte_of(words[(b >> 2) as usize], b);
            let mut v = b0;
            if self.p.format == 1 {
                v = b0 | byte_of(words[((b + 1) >> 2) as usize], b + 1) << 8;
            } else if self.p.format == 2 {
                let g = byte_of(words[((b + 1) >> 2) as usize], b + 1);
                let bl = byte_of(words[((b + 2) >> 2) as usize], b + 2);
                v = (77 * b0 + 150 * g + 29 * bl + 128) >> 8;
            }
            self.win[t][o] = v;
        }
        let c0 = (self.qx * 4) as i32 - h;
        for o in (0..h).rev() {
            if c0 + o < 0 {
                self.win[t][o as usize] = self.win[t][o as usize + 1];
            }
        }
        for o in h as usize + 1..wc {
            if c0 + o as i32 >= self.p.width as i32 {
                self.win[t][o] = self.win[t][o - 1];
            }
        }
    }

    fn slide(&mut self, dr: i32) {
        let r = self.p.dispersion_radius as usize;
        let wc = 4 + 2 * (self.p.area_radius as usize + r);
        for t in 0..2 * r {
            for o in 0..wc {
                self.win[t][o] = self.win[t + 1][o];
            }
        }
        let y = (dr + r as i32).clamp(0, self.p.height as i32 - 1) as u32;
        self.load_row(2 * r, y);
    }

    fn area_row(&self) -> [u32; 4] {
        let (r, a) = (
            self.p.dispersion_radius as usize,
            self.p.area_radius as usize,
        );
        let dc = 4 + 2 * a;
        let n = 2 * r + 1;
        let mut d = [0u32; MAX_DC];
        for i in 0..dc {
            let c = self.win[r][i + r];
            let mut s = 0u32;
            for q in 0..n {
                for p in 0..n {
                    if q != r || p != r {
                        s += (c as i32 - self.win[q][i + p] as i32).unsigned_abs();
                    }
                }
            }
            d[i] = s;
        }
        let c0 = (self.qx * 4) as i32 - a as i32;
        for i in (0..a).rev() {
            if c0 + (i as i32) < 0 {
                d[i] = d[i + 1];
            }
        }
        for i in a + 1..dc {
            if c0 + i as i32 >= self.p.width as i32 {
                d[i] = d[i - 1];
            }
        }
        let mut s = 0u32;
        for &di in &d[..=2 * a] {
            s += di;
        }
        let mut hs = [s, 0, 0, 0];
        for (j, h) in hs.iter_mut().enumerate().skip(1) {
            s = s.wrapping_add(d[j + 2 * a]).wrapping_sub(d[j - 1]);
            *h = s;
        }
        hs
    }
}

fn bytes_per_pixel_code(format: u32) -> u32 {
    match format {
        0 => 1,
        1 => 2,
        _ => 3,
    }
}

fn add4(a: [u32; 4], b: [u32; 4]) -> [u32; 4] {
    std::array::from_fn(|j| a[j].wrapping_add(b[j]))
}

fn sub4(a: [u32; 4], b: [u32; 4]) -> [u32; 4] {
    std::array::from_fn(|j| a[j].wrapping_sub(b[j]))
}

/// Twin of `iqm.wgsl` `main` at invocation (qx, seg): writes the IQM of the
/// quad's column segment into `iqm` (the frame's IQM slot). `narrow` is the
/// shader's NARROW.
pub fn iqm_invocation(
    p: &SweepParams,
    band: &BandParams,
    narrow: bool,
    frame: &[u32],
    iqm: &mut [u32],
    qx: u32,
    seg: u32,
) {
    let qpr = band.stride / 4;
    let ys = band.y0 + seg * band.seg_rows;
    let yend = band.y0 + band.rows;
    if qx >= qpr || ys >= yend {
        return;
    }
    let ye = (ys + band.seg_rows).min(yend);
    let (r, a) = (p.dispersion_radius, p.area_radius);
    let hmax = p.height as i32 - 1;
    let mut inv = IqmInvocation {
        p,
        band,
        frame,
        qx,
        win: [[0; MAX_WC]; MAX_WR],
    };
    let mut ring = [[0u32; 4]; MAX_RING];
    let mut dr = (ys as i32 - a as i32).clamp(0, hmax);
    for t in 0..=2 * r {
        inv.load_row(t as usize, (dr - r as i32 + t as i32).clamp(0, hmax) as u32);
    }
    let mut hcur = inv.area_row();
    ring[0] = hcur;
    let mut acc = hcur;
    for j in 1..=2 * a {
        let want = (ys as i32 - a as i32 + j as i32).clamp(0, hmax);
        if want != dr {
            dr = want;
            inv.slide(dr);
            hcur = inv.area_row();
        }
        ring[j as usize] = hcur;
        acc = add4(acc, hcur);
    }
    for y in ys..ye {
        let q = ((y - band.y0) * qpr + qx) as usize;
        if narrow {
            iqm[2 * q] = acc[0] | acc[1] << 16;
            iqm[2 * q + 1] = acc[2] | acc[3] << 16;
        } else {
            iqm[4 * q..4 * q + 4].copy_from_slice(&acc);
        }
        if y + 1 == ye {
            break;
        }
        let want = (y as i32 + 1 + a as i32).clamp(0, hmax);
        if want != dr {
            dr = want;
            inv.slide(dr);
            hcur = inv.area_row();
        }
        acc = sub4(add4(acc, hcur), ring[0]);
        for j in 0..2 * a as usize {
            ring[j] = ring[j + 1];
        }
        ring[2 * a as usize] = hcur;
    }
}

const MLAP: u32 = 1;
const TENENGRAD: u32 = 2;
const VARIANCE: u32 = 3;

/// Twin of `measure.wgsl` `byte_at`.
fn byte_at(frame: &[u32], b: u32) -> u32 {
    (frame[(b >> 2) as usize] >> (8 * (b & 3))) & 0xff
}

/// Twin of `measure.wgsl` `sample`.
fn sample(p: &SweepParams, band: &BandParams, frame: &[u32], x: i32, y: i32) -> i32 {
    let xc = x.clamp(0, p.width as i32 - 1) as u32;
    let yc = y.clamp(0, p.height as i32 - 1) as u32;
    let b = (yc - band.py0) * band.row_words * 4 + xc * bytes_per_pixel_code(p.format);
    let mut v = byte_at(frame, b);
    if p.format == 1 {
        v |= byte_at(frame, b + 1) << 8;
    } else if p.format == 2 {
        v = (77 * v + 150 * byte_at(frame, b + 1) + 29 * byte_at(frame, b + 2) + 128) >> 8;
    }
    v as i32
}

/// Twin of `measure.wgsl` `point_row0`.
fn point_row0(p: &SweepParams, band: &BandParams) -> u32 {
    band.y0 - band.y0.min(p.area_radius)
}

/// Twin of `measure.wgsl` `point` at invocation (x, t): the per-pixel value
/// at column x of point row t, into `point` (the band's point buffer).
pub fn measure_point_invocation(
    p: &SweepParams,
    band: &BandParams,
    frame: &[u32],
    point: &mut [u32],
    x: u32,
    t: u32,
) {
    let y0 = point_row0(p, band);
    let y = y0 + t;
    let yend = (band.y0 + band.rows + p.area_radius).min(p.height);
    if x >= p.width || y >= yend {
        return;
    }
    let at = |dx: i32, dy: i32| sample(p, band, frame, x as i32 + dx, y as i32 + dy);
    let v = if p.measure == MLAP {
        let s = p.dispersion_radius as i32;
        let c = 2 * at(0, 0);
        ((c - at(-s, 0) - at(s, 0)).abs() + (c - at(0, -s) - at(0, s)).abs()) as u32
    } else if p.measure == TENENGRAD {
        let (nw, n, ne) = (at(-1, -1), at(0, -1), at(1, -1));
        let (w, e) = (at(-1, 0), at(1, 0));
        let (sw, s, se) = (at(-1, 1), at(0, 1), at(1, 1));
        let gx = ne + 2 * e + se - nw - 2 * w - sw;
        let gy = sw + 2 * s + se - nw - 2 * n - ne;
        (gx * gx + gy * gy) as u32
    } else {
        at(0, 0) as u32
    };
    point[(t * band.stride + x) as usize] = v;
}

/// Twin of `measure.wgsl` `main` at invocation (qx, row): the area sums of
/// the quad's 4 pixels into `focus` (the frame's IQM slot).
pub fn measure_area_invocation(
    p: &SweepParams,
    band: &BandParams,
    narrow: bool,
    point: &[u32],
    focus: &mut [u32],
    qx: u32,
    row: u32,
) {
    let qpr = band.stride / 4;
    if qx >= qpr || row >= band.rows {
        return;
    }
    let a = p.area_radius;
    let y0 = point_row0(p, band);
    let y = band.y0 + row;
    let x0 = (qx * 4) as i32 - a as i32;
    let (wmax, hmax) = (p.width as i32 - 1, p.height as i32 - 1);
    let mut s1 = [0u32; 4];
    let mut s2 = [0u32; 4];
    for j in 0..=2 * a {
        let yy = (y as i32 - a as i32 + j as i32).clamp(0, hmax) as u32;
        let base = (yy - y0) * band.stride;
        for i in 0..4 + 2 * a {
            let v = point[(base + (x0 + i as i32).clamp(0, wmax) as u32) as usize];
            for k in 0..4 {
                if i >= k as u32 && i <= k as u32 + 2 * a {
                    s1[k] = s1[k].wrapping_add(v);
                    if p.measure == VARIANCE {
                        s2[k] = s2[k].wrapping_add(v.wrapping_mul(v));
                    }
                }
            }
        }
    }
    let mut acc = s1;
    if p.measure == VARIANCE {
        let n = (2 * a + 1) * (2 * a + 1);
        acc = std::array::from_fn(|k| {
            n.wrapping_mul(s2[k])
                .wrapping_sub(s1[k].wrapping_mul(s1[k]))
        });
    }
    let q = (row * qpr + qx) as usize;
    if narrow {
        focus[2 * q] = acc[0] | acc[1] << 16;
        focus[2 * q + 1] = acc[2] | acc[3] << 16;
    } else {
        focus[4 * q..4 * q + 4].copy_from_slice(&acc);
    }
}

/// Twin of `select.wgsl` `pixel`.
fn pixel(p: &SweepParams, band: &BandParams, frames: &[u32], slot: u32, x: u32, y: u32) -> u32 {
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
fn load_iqm(band: &BandParams, narrow: bool, iqm: &[u32], slot: u32, q: u32) -> [u32; 4] {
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
            let v = load_iqm(band, narrow, iqm, fp.slot, q)[j];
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

/// The buffers of one band.
struct TwinBand {
    params: BandParams,
    frames: Vec<u32>,
    iqm: Vec<u32>,
    point: Vec<u32>,
    state: Vec<[u32; 4]>,
    out: Vec<[u32; 4]>,
}

/// The GPU algorithm run on the CPU through the twins: same plan, same
/// buffers, same dispatches.
pub struct TwinStacker {
    plan: Plan,
    swing_um: f32,
    bands: Vec<TwinBand>,
    batch: BatchParams,
}

impl TwinStacker {
    pub fn new(config: &StackConfig, limits: &PlanLimits) -> Result<Self> {
        config.validate()?;
        let plan = Plan::new(config, limits)?;
        let bands = plan
            .bands
            .iter()
            .map(|b| {
                let s = plan.sizes(b);
                TwinBand {
                    params: *b,
                    frames: vec![0; (s.frames / 4) as usize],
                    iqm: vec![0; (s.iqm / 4) as usize],
                    point: vec![0; (s.point / 4) as usize],
                    state: vec![[0; 4]; (s.state / 16) as usize],
                    out: vec![[0; 4]; (s.out / 16) as usize],
                }
            })
            .collect();
        Ok(TwinStacker {
            plan,
            swing_um: config.swing_um,
            bands,
            batch: BatchParams::default(),
        })
    }

    fn run_batch(&mut self) {
        let p = self.plan.sweep;
        let narrow = self.plan.narrow;
        for b in &mut self.bands {
            let bp = b.params;
            for row in 0..bp.rows {
                for qx in 0..bp.stride / 4 {
                    select_invocation(
                        &p,
                        &bp,
                        narrow,
                        &self.batch,
                        &b.frames,
                        &b.iqm,
                        &mut b.state,
                        qx,
                        row,
                    );
                }
            }
        }
        self.batch.count = 0;
    }
}

impl SweepEngine for TwinStacker {
    fn push(&mut self, frame: FrameView<'_>, plane: u32, neighbour: Neighbour) -> Result<()> {
        let slot = self.batch.count;
        let p = self.plan.sweep;
        for b in &mut self.bands {
            let bp = b.params;
            let words = &mut b.frames
                [(slot * bp.slot_words) as usize..((slot + 1) * bp.slot_words) as usize];
            self.plan
                .pack_band(&bp, frame, bytemuck::cast_slice_mut(words));
            let iqm =
                &mut b.iqm[(slot * bp.iqm_words) as usize..((slot + 1) * bp.iqm_words) as usize];
            if uses_point_pass(&p) {
                for t in 0..point_rows(&p, &bp) {
                    for x in 0..bp.stride {
                        measure_point_invocation(&p, &bp, words, &mut b.point, x, t);
                    }
                }
                for row in 0..bp.rows {
                    for qx in 0..bp.stride / 4 {
                        measure_area_invocation(&p, &bp, self.plan.narrow, &b.point, iqm, qx, row);
                    }
                }
                continue;
            }
            for seg in 0..bp.rows.div_ceil(bp.seg_rows) {
                for qx in 0..bp.stride / 4 {
                    iqm_invocation(&p, &bp, self.plan.narrow, words, iqm, qx, seg);
                }
            }
        }
        self.batch.frames[slot as usize] = PushParams {
            plane,
            inv_plane: 0xFFFF - plane,
            neighbour: neighbour as u32,
            slot,
        };
        self.batch.count += 1;
        if self.batch.count as usize == BATCH {
            self.run_batch();
        }
        Ok(())
    }

    fn finish(&mut self, planes_pushed: u32) -> Result<StackResult> {
        if self.batch.count > 0 {
            self.run_batch();
        }
        let p = self.plan.sweep;
        let mut all = Vec::new();
        for b in &mut self.bands {
            let bp = b.params;
            for row in 0..bp.rows {
                for qx in 0..bp.stride / 4 {
                    finalize_invocation(&p, &bp, &b.state, &mut b.out, qx, row);
                }
            }
            all.extend_from_slice(bytemuck::cast_slice(&b.out));
            let reset = (RESET_FIELDS * bp.quads()) as usize;
            b.state[..reset].fill([0; 4]);
        }
        self.plan.unpack(&all, self.swing_um, planes_pushed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::focus::{measure_reference, FocusMeasure, FocusParams};
    use crate::frame::{Frame, PixelFormat};
    use crate::stack::cpu::CpuStacker;

    fn limits(max_binding: u64, seg_rows: u32) -> PlanLimits {
        PlanLimits {
            max_binding,
            max_buffer: u64::MAX,
            offset_align: 16,
            max_workgroups: 65535,
            seg_rows,
        }
    }

    fn frames(w: u32, h: u32, format: PixelFormat, n: usize, seed: u64) -> Vec<Frame> {
        let mut s = seed;
        let mut next = move || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 33) as u32
        };
        let len = (w * h) as usize * format.channels();
        (0..n)
            .map(|_| {
                // Few levels, so that ties are common.
                let v: Vec<u32> = (0..len).map(|_| next() % 4 * 60).collect();
                match format {
                    PixelFormat::Gray8 => Frame::gray8(w, h, v.iter().map(|&x| x as u8).collect()),
                    PixelFormat::Rgb8 => Frame::rgb8(w, h, v.iter().map(|&x| x as u8).collect()),
                    PixelFormat::Gray16 => {
                        Frame::gray16(w, h, v.iter().map(|&x| (x * 271) as u16).collect())
                    }
                }
                .unwrap()
            })
            .collect()
    }

    fn run(engine: &mut dyn SweepEngine, frames: &[Frame], order: &[usize]) -> StackResult {
        let mut last: Option<usize> = None;
        for &k in order {
            let nb = match last {
                Some(l) if l + 1 == k => Neighbour::Below,
                Some(l) if l == k + 1 => Neighbour::Above,
                _ => Neighbour::None,
            };
            engine.push(frames[k].view(), k as u32, nb).unwrap();
            last = Some(k);
        }
        engine.finish(order.len() as u32).unwrap()
    }

    #[test]
    fn twin_matches_cpu_engine() {
        let cases = [
            (1, 1, PixelFormat::Gray8, 1, 2, 3, u64::MAX, 64),
            (7, 5, PixelFormat::Gray8, 1, 2, 5, u64::MAX, 2),
            (13, 11, PixelFormat::Rgb8, 2, 1, 10, u64::MAX, 3),
            (9, 17, PixelFormat::Gray16, 1, 0, 9, 4096, 4),
            (21, 19, PixelFormat::Gray8, 2, 4, 12, 3000, 5),
            (6, 30, PixelFormat::Rgb8, 1, 3, 17, 2600, 7),
            (3, 8, PixelFormat::Gray16, 3, 2, 4, u64::MAX, 1),
        ];
        let runs = cases
            .iter()
            .flat_map(|c| FocusMeasure::ALL.map(|m| (*c, m)))
            .enumerate();
        for (i, ((w, h, format, r, a, n, max_binding, seg), measure)) in runs {
            let focus = FocusParams {
                dispersion_radius: r,
                area_radius: a,
            };
            let config = StackConfig::new(w, h, format, n)
                .with_focus(focus)
                .with_measure(measure);
            if config.validate().is_err() {
                continue;
            }
            let fr = frames(w, h, format, n, i as u64 + 1);
            let up: Vec<usize> = (0..n).collect();
            let down: Vec<usize> = (0..n).rev().collect();
            let shuffled: Vec<usize> = (0..n).map(|k| (k * 7 + 3) % n).collect();
            let lim = limits(max_binding, seg);
            let mut twin = TwinStacker::new(&config, &lim).unwrap();
            let partial: Vec<usize> = (0..n).filter(|k| k % 3 != 1).collect();
            for order in [&up, &partial, &down, &partial, &shuffled] {
                let want = run(&mut CpuStacker::new(&config), &fr, order);
                let got = run(&mut twin, &fr, order);
                crate::stack::assert_same(&got, &want, &format!("case {i} order {order:?}"));
            }
        }
    }

    /// The two `measure.wgsl` passes, band by band, equal
    /// [`measure_reference`] at every pixel, narrow and wide slots, with and
    /// without bands.
    #[test]
    fn measure_twin_matches_reference() {
        let measures = [
            FocusMeasure::Mlap,
            FocusMeasure::Tenengrad,
            FocusMeasure::Variance,
        ];
        let cases = [
            (1, 1, PixelFormat::Gray8, 1, 2, u64::MAX),
            (7, 5, PixelFormat::Gray8, 1, 0, u64::MAX),
            (13, 11, PixelFormat::Rgb8, 2, 1, u64::MAX),
            (9, 17, PixelFormat::Gray16, 1, 0, 2048),
            (21, 19, PixelFormat::Gray8, 3, 4, 6000),
            (6, 30, PixelFormat::Rgb8, 1, 3, 2600),
            (10, 23, PixelFormat::Gray16, 2, 2, 3000),
        ];
        let mut checked = 0;
        for (i, &(w, h, format, r, a, max_binding)) in cases.iter().enumerate() {
            for measure in measures {
                let focus = FocusParams {
                    dispersion_radius: r,
                    area_radius: a,
                };
                let config = StackConfig::new(w, h, format, 1)
                    .with_focus(focus)
                    .with_measure(measure);
                if config.validate().is_err() {
                    continue;
                }
                let frame = &frames(w, h, format, 1, i as u64 + 7)[0];
                let plan = Plan::new(&config, &limits(max_binding, 4)).unwrap();
                if max_binding != u64::MAX {
                    assert!(plan.bands.len() > 1, "case {i}: one band");
                }
                let p = plan.sweep;
                let mut got = vec![0u32; (w * h) as usize];
                for bp in &plan.bands {
                    let s = plan.sizes(bp);
                    let mut words = vec![0u32; bp.slot_words as usize];
                    plan.pack_band(bp, frame.view(), bytemuck::cast_slice_mut(&mut words));
                    let mut point = vec![0u32; (s.point / 4) as usize];
                    let mut focus = vec![0u32; bp.iqm_words as usize];
                    for t in 0..point_rows(&p, bp) {
                        for x in 0..bp.stride {
                            measure_point_invocation(&p, bp, &words, &mut point, x, t);
                        }
                    }
                    for row in 0..bp.rows {
                        for qx in 0..bp.stride / 4 {
                            measure_area_invocation(
                                &p,
                                bp,
                                plan.narrow,
                                &point,
                                &mut focus,
                                qx,
                                row,
                            );
                        }
                    }
                    for row in 0..bp.rows {
                        for x in 0..w {
                            let q = row * bp.stride / 4 + x / 4;
                            let v = load_iqm(bp, plan.narrow, &focus, 0, q)[(x % 4) as usize];
                            got[((bp.y0 + row) * w + x) as usize] = v;
                        }
                    }
                }
                for y in 0..h {
                    for x in 0..w {
                        let want = measure_reference(&frame.view(), measure, &focus, x, y);
                        assert_eq!(
                            got[(y * w + x) as usize],
                            want,
                            "case {i} {measure:?} at ({x}, {y})"
                        );
                    }
                }
                checked += 1;
            }
        }
        assert!(checked >= 15, "{checked} cases checked");
    }

    #[test]
    fn halo_covers_every_measure() {
        for measure in FocusMeasure::ALL {
            for (r, a) in [(1, 0), (1, 2), (3, 1), (8, 16)] {
                let focus = FocusParams {
                    dispersion_radius: r,
                    area_radius: a,
                };
                let p = StackConfig::new(9, 9, PixelFormat::Gray8, 2)
                    .with_focus(focus)
                    .with_measure(measure)
                    .sweep_params();
                assert!(halo(&p) >= r.max(1) + a);
            }
        }
    }

    #[test]
    fn tiny_bindings_make_several_bands() {
        // The paper's 5×5 window: the limits below are sized for its halo.
        let config = StackConfig::new(21, 40, PixelFormat::Gray8, 3).with_focus(FocusParams::PAPER);
        let plan = Plan::new(&config, &limits(3000, 8)).unwrap();
        assert!(plan.bands.len() > 2, "{} bands", plan.bands.len());
        let rows: u32 = plan.bands.iter().map(|b| b.rows).sum();
        assert_eq!(rows, 40);
        assert!(matches!(
            Plan::new(&config, &limits(64, 8)),
            Err(crate::error::Error::DeviceLimit { .. })
        ));
    }
}
