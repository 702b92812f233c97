//! The CPU backend: the same integer algorithm as the shaders, written to be
//! fast. A frame is processed in row bands in parallel (rayon); within a band,
//! D (paper A Eq. 1, inner sums) is computed row by row in passes that
//! autovectorise, the (2a+1)² area sum is separable (a running vertical sum,
//! then a direct horizontal sum), and the running max-focus selection is
//! branch-free over a packed key `IQM << 16 | (0xFFFF − k)`, so that "greater,
//! lowest plane wins ties" is a single unsigned comparison.
//!
//! Lanes are u16 whenever the largest possible IQM fits (8-bit input with the
//! paper's radii), u32 otherwise; the state is O(1) per pixel.

use rayon::prelude::*;

use super::{finalize_pixel, Neighbour, StackConfig, StackResult, SweepEngine, SweepParams, UNKNOWN};
use crate::error::Result;
use crate::frame::{luma, Frame, FrameView, PixelSlice, Pixels, PixelFormat};

/// An accumulator lane: u16 or u32, with its packed key and its sum type.
trait Lane: Copy + Default + Send + Sync + PartialEq + 'static {
    type Key: Copy + Default + Ord + Send + Sync;
    type Sum: Copy + Default + Send + Sync + std::ops::Add<Output = Self::Sum>;
    const UNKNOWN: Self;
    fn from_u32(v: u32) -> Self;
    fn to_u32(self) -> u32;
    fn wadd(self, o: Self) -> Self;
    fn wsub(self, o: Self) -> Self;
    fn key(self, inv_plane: u16) -> Self::Key;
    fn key_iqm(k: Self::Key) -> u32;
    fn key_inv(k: Self::Key) -> u16;
    fn sum_of(self) -> Self::Sum;
    fn sum_u64(s: Self::Sum) -> u64;
    fn and(self, o: Self) -> Self;
    fn or(self, o: Self) -> Self;
    fn not(self) -> Self;
}

impl Lane for u16 {
    type Key = u32;
    type Sum = u32;
    const UNKNOWN: Self = u16::MAX;
    #[inline(always)]
    fn from_u32(v: u32) -> Self {
        v as u16
    }
    #[inline(always)]
    fn to_u32(self) -> u32 {
        self as u32
    }
    #[inline(always)]
    fn wadd(self, o: Self) -> Self {
        self.wrapping_add(o)
    }
    #[inline(always)]
    fn wsub(self, o: Self) -> Self {
        self.wrapping_sub(o)
    }
    #[inline(always)]
    fn key(self, inv_plane: u16) -> u32 {
        (self as u32) << 16 | inv_plane as u32
    }
    #[inline(always)]
    fn key_iqm(k: u32) -> u32 {
        k >> 16
    }
    #[inline(always)]
    fn key_inv(k: u32) -> u16 {
        k as u16
    }
    #[inline(always)]
    fn sum_of(self) -> u32 {
        self as u32
    }
    #[inline(always)]
    fn sum_u64(s: u32) -> u64 {
        s as u64
    }
    #[inline(always)]
    fn and(self, o: Self) -> Self {
        self & o
    }
    #[inline(always)]
    fn or(self, o: Self) -> Self {
        self | o
    }
    #[inline(always)]
    fn not(self) -> Self {
        !self
    }
}

impl Lane for u32 {
    type Key = u64;
    type Sum = u64;
    const UNKNOWN: Self = u32::MAX;
    #[inline(always)]
    fn from_u32(v: u32) -> Self {
        v
    }
    #[inline(always)]
    fn to_u32(self) -> u32 {
        self
    }
    #[inline(always)]
    fn wadd(self, o: Self) -> Self {
        self.wrapping_add(o)
    }
    #[inline(always)]
    fn wsub(self, o: Self) -> Self {
        self.wrapping_sub(o)
    }
    #[inline(always)]
    fn key(self, inv_plane: u16) -> u64 {
        (self as u64) << 16 | inv_plane as u64
    }
    #[inline(always)]
    fn key_iqm(k: u64) -> u32 {
        (k >> 16) as u32
    }
    #[inline(always)]
    fn key_inv(k: u64) -> u16 {
        k as u16
    }
    #[inline(always)]
    fn sum_of(self) -> u64 {
        self as u64
    }
    #[inline(always)]
    fn sum_u64(s: u64) -> u64 {
        s
    }
    #[inline(always)]
    fn and(self, o: Self) -> Self {
        self & o
    }
    #[inline(always)]
    fn or(self, o: Self) -> Self {
        self | o
    }
    #[inline(always)]
    fn not(self) -> Self {
        !self
    }
}

/// A focus sample: u8 (grey or luma) or u16.
trait Sample: Copy + Default + Send + Sync + 'static {
    fn absdiff<L: Lane>(self, o: Self) -> L;
}

impl Sample for u8 {
    #[inline(always)]
    fn absdiff<L: Lane>(self, o: Self) -> L {
        L::from_u32(self.abs_diff(o) as u32)
    }
}

impl Sample for u16 {
    #[inline(always)]
    fn absdiff<L: Lane>(self, o: Self) -> L {
        L::from_u32(self.abs_diff(o) as u32)
    }
}

/// A row band's share of the sweep state plus its scratch rows.
struct Band<L: Lane, S: Sample, P: Pix> {
    /// Image rows [y0, y1) owned by the band.
    y0: usize,
    y1: usize,
    key: Vec<L::Key>,
    aif: Vec<P>,
    left: Vec<L>,
    right: Vec<L>,
    prev: Vec<L>,
    sum: Vec<L::Sum>,
    /// Edge-padded sample rows [py0, py1) of the image, `w + 2r` wide.
    pad: Vec<S>,
    /// D rows [dy0, dy1) of the image, `w` wide.
    disp: Vec<L>,
    /// Vertical area sums, edge-padded to `w + 2a`.
    vsum: Vec<L>,
    iqm: Vec<L>,
    /// Source pixels of the current row for the AIF (packed RGB for Rgb8).
    src: Vec<P>,
    masks: RowMasks<L>,
}

/// The geometry every band shares.
#[derive(Clone, Copy)]
struct Geometry {
    w: usize,
    h: usize,
    r: usize,
    a: usize,
}

impl<L: Lane, S: Sample, P: Pix> Band<L, S, P> {
    fn new(g: Geometry, y0: usize, y1: usize) -> Self {
        let n = (y1 - y0) * g.w;
        let ext = (y1 - y0 + 2 * (g.r + g.a)).min(g.h);
        Band {
            y0,
            y1,
            key: vec![L::Key::default(); n],
            aif: vec![P::default(); n],
            left: vec![L::UNKNOWN; n],
            right: vec![L::UNKNOWN; n],
            prev: vec![L::default(); n],
            sum: vec![L::Sum::default(); n],
            pad: vec![S::default(); ext * (g.w + 2 * g.r)],
            disp: vec![L::default(); ext * g.w],
            vsum: vec![L::default(); g.w + 2 * g.a],
            iqm: vec![L::default(); g.w],
            src: vec![P::default(); g.w],
            masks: RowMasks {
                better: vec![L::default(); g.w],
                prev_best: vec![L::default(); g.w],
                better32: vec![0; g.w],
            },
        }
    }

    fn reset(&mut self) {
        self.key.iter_mut().for_each(|k| *k = L::Key::default());
        self.sum.iter_mut().for_each(|s| *s = L::Sum::default());
    }

    /// Processes the band's rows of one frame. `row(y)` gives image row y's focus
    /// samples, `src_row(y, out)` its AIF pixels.
    #[inline(always)]
    fn push<'a, R, F>(&mut self, g: Geometry, row: &R, src_row: &F, plane: u32, nb: Neighbour)
    where
        R: Fn(usize) -> &'a [S] + ?Sized,
        F: Fn(usize, &mut [P]) + ?Sized,
    {
        let Geometry { w, h, r, a } = g;
        let clampy = |y: isize| y.clamp(0, h as isize - 1) as usize;
        // D is needed on rows [dy0, dy1), samples on rows [py0, py1).
        let dy0 = clampy(self.y0 as isize - a as isize);
        let dy1 = clampy(self.y1 as isize - 1 + a as isize) + 1;
        let py0 = clampy(dy0 as isize - r as isize);
        let py1 = clampy(dy1 as isize - 1 + r as isize) + 1;
        let pw = w + 2 * r;
        // 1. Edge-padded copies of the sample rows.
        for y in py0..py1 {
            let s = row(y);
            let dst = &mut self.pad[(y - py0) * pw..(y - py0 + 1) * pw];
            dst[r..r + w].copy_from_slice(s);
            for i in 0..r {
                dst[i] = s[0];
                dst[r + w + i] = s[w - 1];
            }
        }
        // 2. D rows: one pass per neighbour offset (p, q), each a streaming,
        //    vectorisable loop over the row.
        for y in dy0..dy1 {
            let d = &mut self.disp[(y - dy0) * w..(y - dy0 + 1) * w];
            d.iter_mut().for_each(|v| *v = L::default());
            let crow = &self.pad[(y - py0) * pw + r..(y - py0) * pw + r + w];
            for q in -(r as isize)..=(r as isize) {
                let yy = clampy(y as isize + q);
                let nrow = &self.pad[(yy - py0) * pw..(yy - py0 + 1) * pw];
                for p in 0..=2 * r {
                    if q == 0 && p == r {
                        continue;
                    }
                    let n = &nrow[p..p + w];
                    for ((dv, &c), &nv) in d.iter_mut().zip(crow).zip(n) {
                        *dv = dv.wadd(c.absdiff::<L>(nv));
                    }
                }
            }
        }
        // 3. Area sums and the selection, row by row.
        let inv = (0xFFFF - plane) as u16;
        let vw = w + 2 * a;
        let drow = |y: isize| {
            let yy = clampy(y);
            (yy - dy0) * w..(yy - dy0 + 1) * w
        };
        {
            let vs = &mut self.vsum[a..a + w];
            vs.iter_mut().for_each(|v| *v = L::default());
            for j in -(a as isize)..=(a as isize) {
                let dr = &self.disp[drow(self.y0 as isize + j)];
                for (v, &dv) in vs.iter_mut().zip(dr) {
                    *v = v.wadd(dv);
                }
            }
        }
        for y in self.y0..self.y1 {
            if y > self.y0 {
                // Running vertical sum: add the row entering, drop the row leaving.
                let (add, sub) = (drow(y as isize + a as isize), drow(y as isize - 1 - a as isize));
                let vs = &mut self.vsum[a..a + w];
                for ((v, &ad), &sb) in vs.iter_mut().zip(&self.disp[add]).zip(&self.disp[sub]) {
                    *v = v.wadd(ad).wsub(sb);
                }
            }
            let (l, rr) = (self.vsum[a], self.vsum[a + w - 1]);
            for i in 0..a {
                self.vsum[i] = l;
                self.vsum[a + w + i] = rr;
            }
            self.iqm.copy_from_slice(&self.vsum[..w]);
            for i in 1..=2 * a {
                for (o, &v) in self.iqm.iter_mut().zip(&self.vsum[i..i + w]) {
                    *o = o.wadd(v);
                }
            }
            debug_assert!(self.vsum.len() == vw);
            src_row(y, &mut self.src);
            let o = (y - self.y0) * w..(y - self.y0 + 1) * w;
            select_row(
                &self.iqm,
                &self.src,
                &mut self.key[o.clone()],
                &mut self.aif[o.clone()],
                &mut self.left[o.clone()],
                &mut self.right[o.clone()],
                &mut self.prev[o.clone()],
                &mut self.sum[o],
                &mut self.masks,
                inv,
                nb,
            );
        }
    }
}

/// A pixel of the AIF store: u8, u16, or packed RGB in a u32.
trait Pix: Copy + Default + Send + Sync + 'static {
    /// `if mask != 0 { new } else { old }`, written as bit operations so that
    /// the loop vectorises; `mask` is all ones or all zeros.
    fn blend(mask: u32, new: Self, old: Self) -> Self;
}

impl Pix for u8 {
    #[inline(always)]
    fn blend(mask: u32, new: Self, old: Self) -> Self {
        let m = mask as u8;
        (new & m) | (old & !m)
    }
}

impl Pix for u16 {
    #[inline(always)]
    fn blend(mask: u32, new: Self, old: Self) -> Self {
        let m = mask as u16;
        (new & m) | (old & !m)
    }
}

impl Pix for u32 {
    #[inline(always)]
    fn blend(mask: u32, new: Self, old: Self) -> Self {
        (new & mask) | (old & !mask)
    }
}

/// Per-row masks of the selection (scratch, one row).
#[derive(Default)]
struct RowMasks<L> {
    /// All ones where the pixel's best plane changed to this frame.
    better: Vec<L>,
    /// All ones where the best plane (before this frame) was the previous frame's.
    prev_best: Vec<L>,
    /// `better` widened or narrowed to 32 bits, for the AIF blend.
    better32: Vec<u32>,
}

/// The running max-focus selection over one row, branch-free; also keeps the
/// focus values beside the best plane for the sub-plane refinement. Split into
/// loops of one lane width each, which is what lets them vectorise.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn select_row<L: Lane, P: Pix>(
    iqm: &[L],
    src: &[P],
    key: &mut [L::Key],
    aif: &mut [P],
    left: &mut [L],
    right: &mut [L],
    prev: &mut [L],
    sum: &mut [L::Sum],
    masks: &mut RowMasks<L>,
    inv: u16,
    nb: Neighbour,
) {
    let ones = L::UNKNOWN;
    let zero = L::default();
    // The best plane before this frame was the previous frame's (k ∓ 1).
    let was_best = match nb {
        Neighbour::Below => inv.wrapping_add(1),
        Neighbour::Above => inv.wrapping_sub(1),
        Neighbour::None => 0,
    };
    for (((k, &v), b), pb) in key
        .iter_mut()
        .zip(iqm)
        .zip(masks.better.iter_mut())
        .zip(masks.prev_best.iter_mut())
    {
        let old = *k;
        let new = v.key(inv);
        *b = if new > old { ones } else { zero };
        *pb = if L::key_inv(old) == was_best { ones } else { zero };
        *k = new.max(old);
    }
    for (b32, &b) in masks.better32.iter_mut().zip(&masks.better) {
        *b32 = 0u32.wrapping_sub(b.to_u32() & 1);
    }
    for ((a, &s), &m) in aif.iter_mut().zip(src).zip(&masks.better32) {
        *a = P::blend(m, s, *a);
    }
    for (sm, &v) in sum.iter_mut().zip(iqm) {
        *sm = *sm + v.sum_of();
    }
    // Which neighbour the previous frame (in `prev`) is, and which one this
    // frame (`v`) becomes when the best plane stays the previous frame's.
    let (towards_prev, towards_this) = match nb {
        Neighbour::Below => (&mut *left, &mut *right),
        Neighbour::Above => (&mut *right, &mut *left),
        Neighbour::None => {
            for ((l, r), &b) in left.iter_mut().zip(right.iter_mut()).zip(&masks.better) {
                *l = L::or(L::and(b, ones), L::and(L::not(b), *l));
                *r = L::or(L::and(b, ones), L::and(L::not(b), *r));
            }
            prev.copy_from_slice(iqm);
            return;
        }
    };
    for (((tp, &p), &b), tt) in towards_prev
        .iter_mut()
        .zip(prev.iter())
        .zip(&masks.better)
        .zip(towards_this.iter_mut())
    {
        *tp = L::or(L::and(b, p), L::and(L::not(b), *tp));
        // New best: the other side is not seen yet.
        *tt = L::or(L::and(b, ones), L::and(L::not(b), *tt));
    }
    for (((tt, &v), &b), &pb) in towards_this
        .iter_mut()
        .zip(iqm)
        .zip(&masks.better)
        .zip(&masks.prev_best)
    {
        let take = L::and(L::not(b), pb);
        *tt = L::or(L::and(take, v), L::and(L::not(take), *tt));
    }
    prev.copy_from_slice(iqm);
}

/// All bands of one lane/sample/pixel combination.
struct Engine<L: Lane, S: Sample, P: Pix> {
    g: Geometry,
    bands: Vec<Band<L, S, P>>,
    /// Luma rows of the current frame (Rgb8 only).
    luma: Vec<u8>,
}

impl<L: Lane, S: Sample, P: Pix> Engine<L, S, P> {
    fn new(c: &StackConfig) -> Self {
        let g = Geometry {
            w: c.width as usize,
            h: c.height as usize,
            r: c.focus.dispersion_radius as usize,
            a: c.focus.area_radius as usize,
        };
        let threads = rayon::current_num_threads().max(1);
        let rows = g.h.div_ceil(4 * threads).max(16).min(g.h);
        let bands = (0..g.h)
            .step_by(rows)
            .map(|y0| Band::new(g, y0, (y0 + rows).min(g.h)))
            .collect();
        let luma = if c.format == PixelFormat::Rgb8 {
            vec![0; g.w * g.h]
        } else {
            Vec::new()
        };
        Engine { g, bands, luma }
    }

    fn run<'a, R, F>(&mut self, row: &R, src_row: &F, plane: u32, nb: Neighbour)
    where
        R: Fn(usize) -> &'a [S] + Sync,
        F: Fn(usize, &mut [P]) + Sync,
    {
        let g = self.g;
        let simd = simd_level();
        self.bands.par_iter_mut().for_each(|b| {
            dispatch(simd, || b.push(g, row, src_row, plane, nb));
        });
    }

    fn finish(&mut self, p: &SweepParams) -> (Vec<u16>, Vec<u8>, Vec<u32>, Vec<f32>, Vec<f32>, Vec<P>) {
        let n = self.g.w * self.g.h;
        let mut index = vec![0u16; n];
        let mut height = vec![0u8; n];
        let mut peak = vec![0u32; n];
        let mut depth = vec![0f32; n];
        let mut conf = vec![0f32; n];
        let mut aif = vec![P::default(); n];
        let w = self.g.w;
        // Split every output by band rows, then fill the bands in parallel.
        let mut parts = Vec::with_capacity(self.bands.len());
        {
            let (mut ix, mut he, mut pe, mut de, mut co, mut ai) = (
                &mut index[..],
                &mut height[..],
                &mut peak[..],
                &mut depth[..],
                &mut conf[..],
                &mut aif[..],
            );
            for b in &self.bands {
                let m = (b.y1 - b.y0) * w;
                let (a0, a1) = std::mem::take(&mut ix).split_at_mut(m);
                let (b0, b1) = std::mem::take(&mut he).split_at_mut(m);
                let (c0, c1) = std::mem::take(&mut pe).split_at_mut(m);
                let (d0, d1) = std::mem::take(&mut de).split_at_mut(m);
                let (e0, e1) = std::mem::take(&mut co).split_at_mut(m);
                let (f0, f1) = std::mem::take(&mut ai).split_at_mut(m);
                parts.push((a0, b0, c0, d0, e0, f0));
                (ix, he, pe, de, co, ai) = (a1, b1, c1, d1, e1, f1);
            }
        }
        self.bands
            .par_iter_mut()
            .zip(parts)
            .for_each(|(b, (ix, he, pe, de, co, ai))| {
                for i in 0..b.key.len() {
                    let k = b.key[i];
                    let plane = 0xFFFF - L::key_inv(k) as u32;
                    let iqm = L::key_iqm(k);
                    let un = |v: L| if v == L::UNKNOWN { UNKNOWN } else { v.to_u32() };
                    let s = L::sum_u64(b.sum[i]);
                    let f = finalize_pixel(p, plane, iqm, un(b.left[i]), un(b.right[i]), s as u32, (s >> 32) as u32);
                    ix[i] = plane as u16;
                    he[i] = f.height;
                    pe[i] = iqm;
                    de[i] = f.depth_um;
                    co[i] = f.confidence;
                }
                ai.copy_from_slice(&b.aif);
                b.reset();
            });
        (index, height, peak, depth, conf, aif)
    }
}

/// Which vector extension the hot loops are compiled for at run time.
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Simd {
    Baseline,
    #[cfg(target_arch = "x86_64")]
    Avx2,
}

fn simd_level() -> Simd {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx2") {
            return Simd::Avx2;
        }
    }
    Simd::Baseline
}

/// Runs `f` compiled for the detected vector extension. Rust has no portable
/// way to multiversion a generic closure, and the `multiversion` crate does not
/// take closures, so this is the few lines it takes by hand: `f` is inlined into
/// a `#[target_feature]` function.
#[inline(always)]
fn dispatch<F: FnOnce()>(simd: Simd, f: F) {
    match simd {
        Simd::Baseline => f(),
        #[cfg(target_arch = "x86_64")]
        Simd::Avx2 => {
            #[target_feature(enable = "avx2")]
            unsafe fn avx2<F: FnOnce()>(f: F) {
                f()
            }
            // SAFETY: only reached when the CPU reports AVX2.
            unsafe { avx2(f) }
        }
    }
}

enum Inner {
    Gray8Narrow(Engine<u16, u8, u8>),
    Gray8Wide(Engine<u32, u8, u8>),
    Gray16(Engine<u32, u16, u16>),
    Rgb8Narrow(Engine<u16, u8, u32>),
    Rgb8Wide(Engine<u32, u8, u32>),
}

/// The CPU sweep engine.
pub struct CpuStacker {
    params: SweepParams,
    config: StackConfig,
    inner: Inner,
}

impl CpuStacker {
    pub fn new(config: &StackConfig) -> Self {
        let narrow = config.focus.max_iqm(config.format.max_value()) < u16::MAX as u64;
        let inner = match (config.format, narrow) {
            (PixelFormat::Gray8, true) => Inner::Gray8Narrow(Engine::new(config)),
            (PixelFormat::Gray8, false) => Inner::Gray8Wide(Engine::new(config)),
            (PixelFormat::Gray16, _) => Inner::Gray16(Engine::new(config)),
            (PixelFormat::Rgb8, true) => Inner::Rgb8Narrow(Engine::new(config)),
            (PixelFormat::Rgb8, false) => Inner::Rgb8Wide(Engine::new(config)),
        };
        CpuStacker {
            params: config.sweep_params(),
            config: *config,
            inner,
        }
    }
}

/// Row `y` of a tightly packed `w`-wide image.
fn rows<'a, T: Sync>(data: &'a [T], w: usize) -> impl Fn(usize) -> &'a [T] + Sync + 'a {
    move |y| &data[y * w..(y + 1) * w]
}

impl SweepEngine for CpuStacker {
    fn push(&mut self, frame: FrameView<'_>, plane: u32, nb: Neighbour) -> Result<()> {
        let w = self.config.width as usize;
        match (&mut self.inner, frame.pixels()) {
            (Inner::Gray8Narrow(e), PixelSlice::Gray8(s)) => {
                e.run(&rows(s, w), &|y, out: &mut [u8]| out.copy_from_slice(&s[y * w..(y + 1) * w]), plane, nb)
            }
            (Inner::Gray8Wide(e), PixelSlice::Gray8(s)) => {
                e.run(&rows(s, w), &|y, out: &mut [u8]| out.copy_from_slice(&s[y * w..(y + 1) * w]), plane, nb)
            }
            (Inner::Gray16(e), PixelSlice::Gray16(s)) => {
                e.run(&rows(s, w), &|y, out: &mut [u16]| out.copy_from_slice(&s[y * w..(y + 1) * w]), plane, nb)
            }
            (Inner::Rgb8Narrow(e), PixelSlice::Rgb8(s)) => rgb_push(e, s, w, plane, nb),
            (Inner::Rgb8Wide(e), PixelSlice::Rgb8(s)) => rgb_push(e, s, w, plane, nb),
            _ => {
                return Err(crate::error::Error::FormatMismatch {
                    want: self.config.format,
                    got: frame.format(),
                })
            }
        }
        Ok(())
    }

    fn finish(&mut self, planes_pushed: u32) -> Result<StackResult> {
        let p = self.params;
        let (w, h) = (self.config.width, self.config.height);
        let (index, height_map, peak, depth_um, confidence, aif) = match &mut self.inner {
            Inner::Gray8Narrow(e) => {
                let (a, b, c, d, f, px) = e.finish(&p);
                (a, b, c, d, f, Frame::new(w, h, Pixels::Gray8(px))?)
            }
            Inner::Gray8Wide(e) => {
                let (a, b, c, d, f, px) = e.finish(&p);
                (a, b, c, d, f, Frame::new(w, h, Pixels::Gray8(px))?)
            }
            Inner::Gray16(e) => {
                let (a, b, c, d, f, px) = e.finish(&p);
                (a, b, c, d, f, Frame::new(w, h, Pixels::Gray16(px))?)
            }
            Inner::Rgb8Narrow(e) => {
                let (a, b, c, d, f, px) = e.finish(&p);
                (a, b, c, d, f, Frame::new(w, h, Pixels::Rgb8(unpack_rgb(&px)))?)
            }
            Inner::Rgb8Wide(e) => {
                let (a, b, c, d, f, px) = e.finish(&p);
                (a, b, c, d, f, Frame::new(w, h, Pixels::Rgb8(unpack_rgb(&px)))?)
            }
        };
        Ok(StackResult {
            width: w,
            height: h,
            planes: p.planes,
            swing_um: self.config.swing_um,
            planes_pushed,
            aif,
            index,
            height_map,
            peak,
            depth_um,
            confidence,
        })
    }
}

fn rgb_push<L: Lane>(e: &mut Engine<L, u8, u32>, s: &[u8], w: usize, plane: u32, nb: Neighbour) {
    let mut luma_buf = std::mem::take(&mut e.luma);
    luma_buf
        .par_chunks_mut(w)
        .zip(s.par_chunks(3 * w))
        .for_each(|(l, rgb)| {
            for (o, px) in l.iter_mut().zip(rgb.chunks_exact(3)) {
                *o = luma(px[0], px[1], px[2]);
            }
        });
    let src = |y: usize, out: &mut [u32]| {
        for (o, px) in out.iter_mut().zip(s[3 * y * w..3 * (y + 1) * w].chunks_exact(3)) {
            *o = px[0] as u32 | (px[1] as u32) << 8 | (px[2] as u32) << 16;
        }
    };
    e.run(&rows(&luma_buf, w), &src, plane, nb);
    e.luma = luma_buf;
}

fn unpack_rgb(px: &[u32]) -> Vec<u8> {
    px.iter()
        .flat_map(|&p| [p as u8, (p >> 8) as u8, (p >> 16) as u8])
        .collect()
}
