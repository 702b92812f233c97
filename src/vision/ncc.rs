//! Template matching by zero-mean normalised cross-correlation (paper A
//! §V.A: the tip template's NCC maximum in each focal image gives X, Y).
//!
//! Hand-written because imageproc's `match_template` sums every placement
//! directly in scalar code, about 45× slower than OpenCV's
//! `TM_CCOEFF_NORMED` on a 1024² image with a 32² template. Here the image
//! statistics of every placement come from integral images of I and I²
//! (exact in integers), and the one term that depends on the template, the
//! cross-correlation, is a register-blocked multiply-add over the template
//! that the compiler vectorises (AVX-512, AVX2+FMA or the baseline, picked
//! at run time) and rayon spreads over the rows.
//!
//! For a placement (x, y) of a w×h template T (n = w·h pixels) over the
//! image I:
//!
//! ```text
//!            Σ (I − Ī)(T − T̄)               n·Σ I·T − Σ I · Σ T
//! NCC = ─────────────────────────── = ──────────────────────────────────────
//!       √( Σ (I − Ī)² · Σ (T − T̄)² )   √((n·Σ I² − (Σ I)²)(n·Σ T² − (Σ T)²))
//! ```
//!
//! in [-1, 1], and 0 where the image patch or the template is flat.

use super::{invalid, is_empty, GrayImage, Rect};
use crate::error::Result;
use crate::simd::{simd_level, Level, Simd};
use rayon::prelude::*;

/// The NCC score of every placement of the template's top-left corner
/// inside the searched region.
#[derive(Debug, Clone, PartialEq)]
pub struct NccMap {
    /// Image column and row of the placement stored first (the searched
    /// window's top-left corner; 0, 0 without a window).
    pub x0: u32,
    pub y0: u32,
    /// Placements per row and rows: region size − template size + 1.
    pub width: u32,
    pub height: u32,
    /// Row-major scores in [-1, 1].
    pub scores: Vec<f32>,
    /// The template's size.
    pub template_width: u32,
    pub template_height: u32,
}

impl NccMap {
    /// The score of the placement whose top-left corner is at image column
    /// `x`, row `y`; `None` outside the map.
    pub fn score_at(&self, x: u32, y: u32) -> Option<f32> {
        let (mx, my) = (x.checked_sub(self.x0)?, y.checked_sub(self.y0)?);
        (mx < self.width && my < self.height)
            .then(|| self.scores[my as usize * self.width as usize + mx as usize])
    }
}

/// The best placement of a template.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Match {
    /// Image column and row of the template's top-left corner.
    pub x: u32,
    pub y: u32,
    /// Its NCC score.
    pub score: f32,
    /// The top-left corner refined by a parabola through the scores beside
    /// the peak, separately in x and y (no refinement on the map's edge).
    pub subpixel: [f64; 2],
}

impl Match {
    /// Where the template's pixel (`tx`, `ty`) lies in the image, subpixel.
    pub fn locate(&self, tx: f64, ty: f64) -> [f64; 2] {
        [self.subpixel[0] + tx, self.subpixel[1] + ty]
    }
}

/// Checks the sizes; returns the searched region.
fn region(image: &GrayImage, template: &GrayImage, window: Option<Rect>) -> Result<Rect> {
    if is_empty(template) {
        return Err(invalid("NCC: the template is empty"));
    }
    if is_empty(image) {
        return Err(invalid("NCC: the image is empty"));
    }
    let full = Rect::new(0, 0, image.width(), image.height());
    let r = window.map_or(full, |w| w.clip(image.width(), image.height()));
    if r.width < template.width() || r.height < template.height() {
        return Err(invalid(format!(
            "NCC: the template ({}x{}) is larger than the searched region ({}x{} at {},{})",
            template.width(),
            template.height(),
            r.width,
            r.height,
            r.x,
            r.y
        )));
    }
    Ok(r)
}

/// The zero-mean NCC of `template` at every placement inside `window` (the
/// whole image when `None`; a window is clipped to the image). Errors:
/// empty image or template, template larger than the searched region.
pub fn match_template_ncc(
    image: &GrayImage,
    template: &GrayImage,
    window: Option<Rect>,
) -> Result<NccMap> {
    let r = region(image, template, window)?;
    let (tw, th) = (template.width() as usize, template.height() as usize);
    let (rw, rh) = (r.width as usize, r.height as usize);
    let (mw, mh) = (rw - tw + 1, rh - th + 1);
    let n = (tw * th) as f64;
    let iw = image.width() as usize;
    let src = image.as_raw();

    // The region as I − 128 in f32 (exact), for the cross term; rows padded
    // with MAX_BLOCK zeros so that every block of placements is a full one.
    // And ROWS − 1 zero rows below, for the last group of placement rows.
    let stride = rw + MAX_BLOCK;
    let mut img = vec![0f32; stride * (rh + ROWS - 1)];
    for (y, row) in img.chunks_exact_mut(stride).take(rh).enumerate() {
        let row = &mut row[..rw];
        let s = &src[(r.y as usize + y) * iw + r.x as usize..][..rw];
        row.iter_mut()
            .zip(s)
            .for_each(|(d, &v)| *d = v as f32 - 128.0);
    }
    // Integral images of I and I² over the region, (rw+1)×(rh+1).
    let (s1, s2) = integrals(src, iw, r);
    // The template as n·T − ΣT: it sums to exactly 0, so the cross term
    // Σ(I − 128)·T'' is n·Σ(I − Ī)(T − T̄) whatever the offset.
    let t_sum: u64 = template.iter().map(|&v| v as u64).sum();
    let t_sq: u64 = template.iter().map(|&v| (v as u64) * (v as u64)).sum();
    let tn = (tw * th) as u64;
    let tmpl: Vec<f32> = template
        .iter()
        .map(|&v| ((tn * v as u64) as i64 - t_sum as i64) as f32)
        .collect();
    // ROWS − 1 zero rows above and below: every group of ROWS placement
    // rows then walks the same image rows with no case at the ends.
    let tmpl = [
        vec![0f32; (ROWS - 1) * tw],
        tmpl,
        vec![0f32; (ROWS - 1) * tw],
    ]
    .concat();
    let vt = n * t_sq as f64 - (t_sum as f64) * (t_sum as f64);

    let simd = simd_level();
    let mut scores = vec![0f32; mw * mh];
    scores
        .par_chunks_mut(ROWS * mw)
        .enumerate()
        .for_each(|(g, group)| {
            cross_rows(
                simd,
                &img[g * ROWS * stride..],
                stride,
                &tmpl,
                tw,
                th,
                mw,
                group,
            );
            for (q, out) in group.chunks_exact_mut(mw).enumerate() {
                let y = g * ROWS + q;
                let w1 = rw + 1;
                // Box sums over the template's footprint from the integral
                // rows above and below it, as slices so the loop has no
                // bounds checks.
                let (a, b) = (
                    box_sums(&s1, w1, y, th, tw, mw),
                    box_sums(&s2, w1, y, th, tw, mw),
                );
                for ((o, a), b) in out.iter_mut().zip(a).zip(b) {
                    // Exact in f64 while n ≤ 370 000 (n²·255² < 2⁵³).
                    let vi = n * b - a * a;
                    *o = if vi <= 0.0 || vt <= 0.0 {
                        0.0
                    } else {
                        ((*o as f64) / (vi * vt).sqrt()).clamp(-1.0, 1.0) as f32
                    };
                }
            }
        });
    Ok(NccMap {
        x0: r.x,
        y0: r.y,
        width: mw as u32,
        height: mh as u32,
        scores,
        template_width: tw as u32,
        template_height: th as u32,
    })
}

/// The sums over the template's footprint of placement row `y`, from the
/// integral rows above and below it (`w1` wide), as slices so that the loop
/// has no bounds checks.
fn box_sums(
    s: &[u64],
    w1: usize,
    y: usize,
    th: usize,
    tw: usize,
    mw: usize,
) -> impl Iterator<Item = f64> + '_ {
    let (top, bot) = (&s[y * w1..][..w1], &s[(y + th) * w1..][..w1]);
    top[..mw]
        .iter()
        .zip(&top[tw..tw + mw])
        .zip(bot[..mw].iter().zip(&bot[tw..tw + mw]))
        .map(|((&tl, &tr), (&bl, &br))| ((br - bl) - (tr - tl)) as f64)
}

/// Integral images of I and I² over `r` of a row-major image of width `iw`.
fn integrals(src: &[u8], iw: usize, r: Rect) -> (Vec<u64>, Vec<u64>) {
    let (rw, rh) = (r.width as usize, r.height as usize);
    let w1 = rw + 1;
    let mut s1 = vec![0u64; w1 * (rh + 1)];
    let mut s2 = vec![0u64; w1 * (rh + 1)];
    for y in 0..rh {
        let s = &src[(r.y as usize + y) * iw + r.x as usize..][..rw];
        let (mut a, mut b) = (0u64, 0u64);
        for (x, &v) in s.iter().enumerate() {
            a += v as u64;
            b += (v as u64) * (v as u64);
            s1[(y + 1) * w1 + x + 1] = s1[y * w1 + x + 1] + a;
            s2[(y + 1) * w1 + x + 1] = s2[y * w1 + x + 1] + b;
        }
    }
    (s1, s2)
}

/// a·b + c, fused or not: `f32::mul_add` is one instruction with FMA but a
/// slow library call without it.
trait Madd {
    fn madd(a: f32, b: f32, c: f32) -> f32;
}
struct Plain;
struct Fused;
impl Madd for Plain {
    #[inline(always)]
    fn madd(a: f32, b: f32, c: f32) -> f32 {
        a * b + c
    }
}
impl Madd for Fused {
    #[inline(always)]
    fn madd(a: f32, b: f32, c: f32) -> f32 {
        a.mul_add(b, c)
    }
}

/// Placement rows computed together: each image row loaded feeds ROWS
/// template rows.
const ROWS: usize = 2;

/// The cross term `out[q·mw + x] = Σ_j Σ_i img[(q + j)·stride + x + i] ·
/// T[j][i]` for the (up to) ROWS placement rows of `out`; `tmpl` is the
/// template with ROWS − 1 zero rows above and below.
#[allow(clippy::too_many_arguments)]
fn cross_rows(
    simd: Simd,
    img: &[f32],
    stride: usize,
    tmpl: &[f32],
    tw: usize,
    th: usize,
    mw: usize,
    out: &mut [f32],
) {
    match simd.level() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: a `Simd` of level Avx512 is only made on CPUs that report
        // AVX-512 F (and with it AVX2 and FMA).
        Level::Avx512 => unsafe { cross_rows_avx512(img, stride, tmpl, tw, th, mw, out) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: a `Simd` of level Avx2 is only made on CPUs that report
        // AVX2, and `fma` only where they report FMA.
        Level::Avx2 if simd.fma() => unsafe { cross_rows_avx2(img, stride, tmpl, tw, th, mw, out) },
        _ => cross_rows_generic::<Plain, 16>(img, stride, tmpl, tw, th, mw, out),
    }
}

/// [`cross_rows`] compiled for AVX2 and FMA.
///
/// # Safety
/// Only on CPUs that report AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn cross_rows_avx2(
    img: &[f32],
    stride: usize,
    tmpl: &[f32],
    tw: usize,
    th: usize,
    mw: usize,
    out: &mut [f32],
) {
    cross_rows_generic::<Fused, 32>(img, stride, tmpl, tw, th, mw, out)
}

/// [`cross_rows`] compiled for AVX-512 F.
///
/// # Safety
/// Only on CPUs that report AVX-512 F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn cross_rows_avx512(
    img: &[f32],
    stride: usize,
    tmpl: &[f32],
    tw: usize,
    th: usize,
    mw: usize,
    out: &mut [f32],
) {
    cross_rows_generic::<Fused, 64>(img, stride, tmpl, tw, th, mw, out)
}

/// The widest block of placements of any [`cross_rows`] variant.
const MAX_BLOCK: usize = 64;

/// The cross term, `B` placements of ROWS rows at a time held in registers
/// while the template is walked once. The rows of `img` must extend `B`
/// samples past the last placement's template and ROWS − 1 rows below
/// (zero padding): the last block is computed whole and only its valid
/// placements are kept.
#[inline(always)]
fn cross_rows_generic<M: Madd, const B: usize>(
    img: &[f32],
    stride: usize,
    tmpl: &[f32],
    tw: usize,
    th: usize,
    mw: usize,
    out: &mut [f32],
) {
    let rows = out.len() / mw;
    let mut xb = 0;
    while xb < mw {
        let mut acc = [[0f32; B]; ROWS];
        for r in 0..th + ROWS - 1 {
            let row = &img[r * stride + xb..];
            // Placement row q meets template row r − q here (padded index
            // r + ROWS − 1 − q).
            let t: [&[f32]; ROWS] = std::array::from_fn(|q| &tmpl[(r + ROWS - 1 - q) * tw..][..tw]);
            for i in 0..tw {
                let s = &row[i..i + B];
                for q in 0..ROWS {
                    let tv = t[q][i];
                    for k in 0..B {
                        acc[q][k] = M::madd(tv, s[k], acc[q][k]);
                    }
                }
            }
        }
        let n = B.min(mw - xb);
        for (q, a) in acc.iter().enumerate().take(rows) {
            out[q * mw + xb..][..n].copy_from_slice(&a[..n]);
        }
        xb += B;
    }
}

/// The same map by the definition: per placement, the means and then the
/// sums, in f64. Slow (w·h·W·H); the reference the tests hold the fast path
/// to.
pub fn match_template_ncc_naive(
    image: &GrayImage,
    template: &GrayImage,
    window: Option<Rect>,
) -> Result<NccMap> {
    let r = region(image, template, window)?;
    let (tw, th) = (template.width(), template.height());
    let (mw, mh) = (r.width - tw + 1, r.height - th + 1);
    let n = (tw * th) as f64;
    let tm = template.iter().map(|&v| v as f64).sum::<f64>() / n;
    let mut scores = Vec::with_capacity((mw * mh) as usize);
    for y in 0..mh {
        for x in 0..mw {
            let px = |i: u32, j: u32| image.get_pixel(r.x + x + i, r.y + y + j)[0] as f64;
            let mut im = 0.0;
            for j in 0..th {
                for i in 0..tw {
                    im += px(i, j);
                }
            }
            im /= n;
            let (mut c, mut vi, mut vt) = (0.0, 0.0, 0.0);
            for j in 0..th {
                for i in 0..tw {
                    let a = px(i, j) - im;
                    let b = template.get_pixel(i, j)[0] as f64 - tm;
                    c += a * b;
                    vi += a * a;
                    vt += b * b;
                }
            }
            let s = if vi > 0.0 && vt > 0.0 {
                c / (vi * vt).sqrt()
            } else {
                0.0
            };
            scores.push(s as f32);
        }
    }
    Ok(NccMap {
        x0: r.x,
        y0: r.y,
        width: mw,
        height: mh,
        scores,
        template_width: tw,
        template_height: th,
    })
}

/// The highest score of the map (the first in raster order among equals;
/// NaN never wins) with its parabolic sub-pixel refinement; `None` for an
/// empty map.
pub fn best_match(map: &NccMap) -> Option<Match> {
    let (w, h) = (map.width as usize, map.height as usize);
    if w == 0 || h == 0 || map.scores.len() != w * h {
        return None;
    }
    let mut best: Option<(usize, f32)> = None;
    for (i, &s) in map.scores.iter().enumerate() {
        if !s.is_nan() && best.is_none_or(|(_, b)| s > b) {
            best = Some((i, s));
        }
    }
    let (i, score) = best?;
    let (mx, my) = (i % w, i / w);
    let at = |x: usize, y: usize| map.scores[y * w + x] as f64;
    let dx = if mx > 0 && mx + 1 < w {
        parabola_offset(at(mx - 1, my), score as f64, at(mx + 1, my))
    } else {
        0.0
    };
    let dy = if my > 0 && my + 1 < h {
        parabola_offset(at(mx, my - 1), score as f64, at(mx, my + 1))
    } else {
        0.0
    };
    let (x, y) = (map.x0 + mx as u32, map.y0 + my as u32);
    Some(Match {
        x,
        y,
        score,
        subpixel: [x as f64 + dx, y as f64 + dy],
    })
}

/// The vertex of the parabola through (−1, a), (0, b), (1, c), in
/// [−0.5, 0.5]; 0 when the three are not a peak.
pub(crate) fn parabola_offset(a: f64, b: f64, c: f64) -> f64 {
    let d = a - 2.0 * b + c;
    if d < 0.0 && d.is_finite() {
        (0.5 * (a - c) / d).clamp(-0.5, 0.5)
    } else {
        0.0
    }
}
