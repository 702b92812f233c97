//! The confidence-weighted domain-transform recursive filter of
//! [`regularize`] (see the module documentation in src/depth/mod.rs).

use rayon::prelude::*;

use super::{confidence_weight, DepthFilterParams};
use crate::error::{Error, Result};
use crate::frame::{Frame, PixelSlice};
use crate::stack::StackResult;

/// The regularised depth of one sweep.
#[derive(Debug, Clone, PartialEq)]
pub struct Regularized {
    /// Depth in µm above plane 0, regularised.
    pub depth_um: Vec<f32>,
    /// `RF(w)`: how much trusted evidence reached each pixel (0 … 1).
    pub support: Vec<f32>,
    /// Pixels whose depth is trusted: their own evidence is strong and agrees
    /// with the regularised depth.
    pub mask: Vec<bool>,
}

/// Regularises `result.depth_um` with the AIF as the guide. Depth where no
/// trusted evidence arrives at all (a blank frame) stays the raw depth.
pub fn regularize(result: &StackResult, params: &DepthFilterParams) -> Result<Regularized> {
    params.validate()?;
    let (w, h) = (result.width as usize, result.height as usize);
    let n = w * h;
    for (name, len) in [
        ("depth_um", result.depth_um.len()),
        ("confidence", result.confidence.len()),
    ] {
        if len != n {
            return Err(Error::InvalidParameter(format!(
                "depth filter: {name} has {len} values for {w}x{h} pixels"
            )));
        }
    }
    if (result.aif.width() as usize, result.aif.height() as usize) != (w, h) {
        return Err(Error::InvalidParameter(format!(
            "depth filter: the AIF is {}x{}, the depth map {w}x{h}",
            result.aif.width(),
            result.aif.height()
        )));
    }
    let mut weights: Vec<f32> = result
        .confidence
        .par_iter()
        .map(|&c| confidence_weight(c, params))
        .collect();
    if params.halo_radius_px > 0 {
        let halo = super::halo::halo_weights(&result.aif, params.halo_radius_px as usize);
        weights.par_iter_mut().zip(&halo).for_each(|(w, h)| *w *= h);
    }
    let mut num: Vec<f32> = result
        .depth_um
        .par_iter()
        .zip(&weights)
        .map(|(&d, &wt)| if d.is_finite() { d * wt } else { 0.0 })
        .collect();
    let mut den: Vec<f32> = result
        .depth_um
        .par_iter()
        .zip(&weights)
        .map(|(&d, &wt)| if d.is_finite() { wt } else { 0.0 })
        .collect();
    let guide = Guide::of(&result.aif);
    let scale = params.sigma_space_px / params.sigma_range / result.aif.format().max_value() as f32;
    for i in 0..params.iterations {
        let feedback = guide.feedback_table(scale, feedback_log(params, i));
        filter_rows(&mut num, &mut den, &guide.across, w, &feedback);
        rayon::join(
            || filter_columns(&mut num, &guide.down, w, &feedback),
            || filter_columns(&mut den, &guide.down, w, &feedback),
        );
    }
    let plane_um = result.swing_um / result.planes.max(1) as f32;
    let tolerance = params.trust_tolerance_planes * plane_um;
    let (depth_um, mask): (Vec<f32>, Vec<bool>) = (0..n)
        .into_par_iter()
        .map(|i| {
            let raw = result.depth_um[i];
            let filtered = if den[i] > 1e-20 { num[i] / den[i] } else { raw };
            let consistent = (raw - filtered).abs() <= tolerance;
            let c = result.confidence[i];
            let trusted = consistent && c >= params.trust_confidence;
            let keep = if consistent {
                keep_raw_share(c, params)
            } else {
                0.0
            };
            (keep * raw + (1.0 - keep) * filtered, trusted)
        })
        .unzip();
    Ok(Regularized {
        depth_um,
        support: den,
        mask,
    })
}

/// How much of its raw depth a consistent pixel keeps: 0 below `c_k0`
/// (`keep_raw_from`), rising linearly to 1 at `c_k0 + 0.2`.
fn keep_raw_share(confidence: f32, params: &DepthFilterParams) -> f32 {
    ((confidence - params.keep_raw_from) / 0.2).clamp(0.0, 1.0)
}

/// `ln a_i` of iteration `i` of `N`: `a = exp(−√2/σ_Hi)` with
/// `σ_Hi = σs·√3·2^(N−i−1)/√(4^N − 1)` (Gastal & Oliveira Eq. 14), so that the
/// iterations together have the spatial extent σs.
fn feedback_log(params: &DepthFilterParams, i: u32) -> f32 {
    let big_n = params.iterations as f64;
    let sigma_h = params.sigma_space_px as f64 * 3f64.sqrt() * 2f64.powf(big_n - i as f64 - 1.0)
        / (4f64.powf(big_n) - 1.0).sqrt();
    (-(2f64.sqrt()) / sigma_h) as f32
}

/// The guide's differences between neighbours, `Σ_c|ΔI_c|` (L1 over the
/// channels, integer), along the rows (`across[y·w + x]`: from x−1 to x)
/// and down the columns (`down[y·w + x]`: from y−1 to y); element 0 of each
/// line is unused. The domain transform's step is `1 + σs/σr·Σ_c|ΔI_c|`
/// (Gastal & Oliveira Eq. 11, the guide in units of full scale), so a
/// pass's feedback `a^step` takes one of `max_diff + 1` values: a table,
/// not an `exp` per pixel.
struct Guide {
    across: Vec<u32>,
    down: Vec<u32>,
    max_diff: u32,
}

impl Guide {
    fn of(aif: &Frame) -> Guide {
        let (w, h) = (aif.width() as usize, aif.height() as usize);
        /// The differences of every pixel to its left and upper neighbour,
        /// from a pixel slice of `c` channels.
        fn diffs<T: Copy + Into<i32> + Sync>(
            p: &[T],
            w: usize,
            h: usize,
            c: usize,
        ) -> (Vec<u32>, Vec<u32>) {
            let d = |i: usize, j: usize| -> u32 {
                (0..c)
                    .map(|k| p[c * i + k].into().abs_diff(p[c * j + k].into()))
                    .sum()
            };
            let mut across = vec![0u32; w * h];
            across.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
                for (x, v) in row.iter_mut().enumerate().skip(1) {
                    *v = d(y * w + x, y * w + x - 1);
                }
            });
            let mut down = vec![0u32; w * h];
            down.par_chunks_mut(w)
                .enumerate()
                .skip(1)
                .for_each(|(y, row)| {
                    for (x, v) in row.iter_mut().enumerate() {
                        *v = d(y * w + x, (y - 1) * w + x);
                    }
                });
            (across, down)
        }
        let ((across, down), channels) = match aif.view().pixels() {
            PixelSlice::Gray8(p) => (diffs(p, w, h, 1), 1),
            PixelSlice::Gray16(p) => (diffs(p, w, h, 1), 1),
            PixelSlice::Rgb8(p) => (diffs(p, w, h, 3), 3),
        };
        Guide {
            across,
            down,
            max_diff: aif.format().max_value() * channels,
        }
    }

    /// `a^(1 + scale·diff)` for every difference there can be.
    fn feedback_table(&self, scale: f32, ln_a: f32) -> Vec<f32> {
        (0..=self.max_diff)
            .map(|d| feedback(scale, d as f32, ln_a))
            .collect()
    }
}

/// The recursive filter's feedback across a guide difference `diff`:
/// `a^(1 + scale·diff) = exp((1 + scale·diff)·ln a)`.
#[inline]
fn feedback(scale: f32, diff: f32, ln_a: f32) -> f32 {
    ((1.0 + scale * diff) * ln_a).exp()
}

/// One horizontal pass of the recursive filter (Gastal & Oliveira Eq. 21),
/// left to right then right to left, over every row of `len` values of
/// `num` and `den` alike: `f[x] += a^d[x]·(f[x−1] − f[x])`.
fn filter_rows(num: &mut [f32], den: &mut [f32], diffs: &[u32], len: usize, table: &[f32]) {
    num.par_chunks_mut(len)
        .zip(den.par_chunks_mut(len))
        .zip(diffs.par_chunks(len))
        .for_each(|((num, den), diffs)| {
            for x in 1..len {
                let v = table[diffs[x] as usize];
                num[x] += v * (num[x - 1] - num[x]);
                den[x] += v * (den[x - 1] - den[x]);
            }
            for x in (0..len.saturating_sub(1)).rev() {
                let v = table[diffs[x + 1] as usize];
                num[x] += v * (num[x + 1] - num[x]);
                den[x] += v * (den[x + 1] - den[x]);
            }
        });
}

/// One vertical pass over the row-major `f` (rows of `w`): top to bottom,
/// then bottom to top, a whole row at a time (the same arithmetic as
/// [`filter_rows`] down every column, in a vectorisable order).
fn filter_columns(f: &mut [f32], diffs: &[u32], w: usize, table: &[f32]) {
    let h = f.len() / w.max(1);
    let mut v = vec![0.0f32; w];
    for y in 1..h {
        for (v, &d) in v.iter_mut().zip(&diffs[y * w..(y + 1) * w]) {
            *v = table[d as usize];
        }
        let (above, below) = f.split_at_mut(y * w);
        let (prev, cur) = (&above[(y - 1) * w..], &mut below[..w]);
        for ((c, &p), &v) in cur.iter_mut().zip(prev).zip(&v) {
            *c += v * (p - *c);
        }
    }
    for y in (0..h.saturating_sub(1)).rev() {
        for (v, &d) in v.iter_mut().zip(&diffs[(y + 1) * w..(y + 2) * w]) {
            *v = table[d as usize];
        }
        let (above, below) = f.split_at_mut((y + 1) * w);
        let (cur, next) = (&mut above[y * w..], &below[..w]);
        for ((c, &n), &v) in cur.iter_mut().zip(next).zip(&v) {
            *c += v * (n - *c);
        }
    }
}

/// The textbook recursive filter, one pixel at a time with plain indexing
/// and an `exp` per step: the reference [`regularize`]'s fast path is tested
/// against. Returns `RF(values)` for the guide of `aif`.
#[cfg(test)]
pub fn recursive_filter_reference(
    values: &[f32],
    aif: &Frame,
    params: &DepthFilterParams,
) -> Vec<f32> {
    let (w, h) = (aif.width() as usize, aif.height() as usize);
    let max = aif.format().max_value() as f32;
    let px = |x: usize, y: usize| -> Vec<f32> {
        match aif.view().pixels() {
            PixelSlice::Gray8(p) => vec![p[y * w + x] as f32],
            PixelSlice::Gray16(p) => vec![p[y * w + x] as f32],
            PixelSlice::Rgb8(p) => (0..3).map(|c| p[3 * (y * w + x) + c] as f32).collect(),
        }
    };
    let step = |a: (usize, usize), b: (usize, usize)| {
        let diff: f32 = px(a.0, a.1)
            .iter()
            .zip(px(b.0, b.1))
            .map(|(p, q)| (p - q).abs())
            .sum();
        diff
    };
    let scale = params.sigma_space_px / params.sigma_range / max;
    let mut f = values.to_vec();
    for i in 0..params.iterations {
        let ln_a = feedback_log(params, i);
        for y in 0..h {
            for x in 1..w {
                let v = feedback(scale, step((x, y), (x - 1, y)), ln_a);
                f[y * w + x] += v * (f[y * w + x - 1] - f[y * w + x]);
            }
            for x in (0..w - 1).rev() {
                let v = feedback(scale, step((x + 1, y), (x, y)), ln_a);
                f[y * w + x] += v * (f[y * w + x + 1] - f[y * w + x]);
            }
        }
        for x in 0..w {
            for y in 1..h {
                let v = feedback(scale, step((x, y), (x, y - 1)), ln_a);
                f[y * w + x] += v * (f[(y - 1) * w + x] - f[y * w + x]);
            }
            for y in (0..h - 1).rev() {
                let v = feedback(scale, step((x, y + 1), (x, y)), ln_a);
                f[y * w + x] += v * (f[(y + 1) * w + x] - f[y * w + x]);
            }
        }
    }
    f
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::PixelFormat;
    use crate::sim::rng::Rng;

    fn result_with(aif: Frame, depth_um: Vec<f32>, confidence: Vec<f32>) -> StackResult {
        let (w, h) = (aif.width(), aif.height());
        let n = (w * h) as usize;
        StackResult {
            width: w,
            height: h,
            planes: 10,
            swing_um: 10.0,
            planes_pushed: 10,
            aif,
            index: vec![0; n],
            height_map: vec![0; n],
            peak: vec![0; n],
            depth_um,
            confidence,
            depth_regularized_um: Vec::new(),
            trusted: Vec::new(),
        }
    }

    #[test]
    fn fast_path_equals_the_textbook_filter() {
        let mut rng = Rng::new(7);
        for (w, h, format) in [
            (37u32, 23u32, PixelFormat::Gray8),
            (16, 41, PixelFormat::Rgb8),
            (29, 30, PixelFormat::Gray16),
        ] {
            let n = (w * h) as usize;
            let aif = match format {
                PixelFormat::Gray8 => {
                    Frame::gray8(w, h, (0..n).map(|_| (rng.next_u64() % 256) as u8).collect())
                }
                PixelFormat::Gray16 => Frame::gray16(
                    w,
                    h,
                    (0..n).map(|_| (rng.next_u64() % 65536) as u16).collect(),
                ),
                PixelFormat::Rgb8 => Frame::rgb8(
                    w,
                    h,
                    (0..3 * n).map(|_| (rng.next_u64() % 256) as u8).collect(),
                ),
            }
            .unwrap();
            let depth: Vec<f32> = (0..n).map(|_| rng.f64() as f32 * 10.0).collect();
            let conf: Vec<f32> = (0..n).map(|_| rng.f64() as f32).collect();
            let params = DepthFilterParams {
                sigma_space_px: 9.0,
                sigma_range: 0.3,
                halo_radius_px: 5,
                ..Default::default()
            };
            let r = result_with(aif.clone(), depth.clone(), conf.clone());
            let fast = regularize(&r, &params).unwrap();
            let halo = super::super::halo::halo_weights(&aif, 5);
            let weights: Vec<f32> = conf
                .iter()
                .zip(&halo)
                .map(|(&c, &h)| confidence_weight(c, &params) * h)
                .collect();
            let num: Vec<f32> = depth.iter().zip(&weights).map(|(d, w)| d * w).collect();
            let num = recursive_filter_reference(&num, &aif, &params);
            let den = recursive_filter_reference(&weights, &aif, &params);
            for i in 0..n {
                let filtered = if den[i] > 1e-20 {
                    num[i] / den[i]
                } else {
                    depth[i]
                };
                let consistent = (depth[i] - filtered).abs() <= params.trust_tolerance_planes;
                let trusted = consistent && conf[i] >= params.trust_confidence;
                let keep = if consistent {
                    keep_raw_share(conf[i], &params)
                } else {
                    0.0
                };
                let want = keep * depth[i] + (1.0 - keep) * filtered;
                assert_eq!(fast.mask[i], trusted);
                assert_eq!(
                    fast.depth_um[i].to_bits(),
                    want.to_bits(),
                    "{w}x{h} pixel {i}"
                );
                assert_eq!(fast.support[i].to_bits(), den[i].to_bits());
            }
        }
    }
}
