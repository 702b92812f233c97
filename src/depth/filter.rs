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
    let guide = Guide::of(&result.aif, params);
    for i in 0..params.iterations {
        let ln_a = feedback_log(params, i);
        filter_rows(&mut num, &mut den, &guide.across, w, ln_a);
        let mut num_t = transpose(&num, w, h);
        let mut den_t = transpose(&den, w, h);
        filter_rows(&mut num_t, &mut den_t, &guide.down, h, ln_a);
        num = transpose(&num_t, h, w);
        den = transpose(&den_t, h, w);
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

/// The domain transform's step between neighbours, `1 + σs/σr·Σ_c|ΔI_c|`
/// (Gastal & Oliveira Eq. 11, L1 over the channels), along the rows
/// (`across[y·w + x]`: from x−1 to x) and down the columns, stored
/// transposed (`down[x·h + y]`: from y−1 to y). Element 0 of each line is
/// unused.
struct Guide {
    across: Vec<f32>,
    down: Vec<f32>,
}

impl Guide {
    fn of(aif: &Frame, params: &DepthFilterParams) -> Guide {
        let (w, h) = (aif.width() as usize, aif.height() as usize);
        let scale = params.sigma_space_px / params.sigma_range / aif.format().max_value() as f32;
        let channels: Vec<Vec<f32>> = match aif.view().pixels() {
            PixelSlice::Gray8(p) => vec![p.iter().map(|&v| v as f32).collect()],
            PixelSlice::Gray16(p) => vec![p.iter().map(|&v| v as f32).collect()],
            PixelSlice::Rgb8(p) => (0..3)
                .map(|c| p.iter().skip(c).step_by(3).map(|&v| v as f32).collect())
                .collect(),
        };
        let step = |i: usize, j: usize| {
            1.0 + scale * channels.iter().map(|c| (c[i] - c[j]).abs()).sum::<f32>()
        };
        let mut across = vec![1.0f32; w * h];
        across.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
            for x in 1..w {
                row[x] = step(y * w + x, y * w + x - 1);
            }
        });
        let mut down = vec![1.0f32; w * h];
        down.par_chunks_mut(h).enumerate().for_each(|(x, col)| {
            for y in 1..h {
                col[y] = step(y * w + x, (y - 1) * w + x);
            }
        });
        Guide { across, down }
    }
}

/// One horizontal pass of the recursive filter (Gastal & Oliveira Eq. 21),
/// left to right then right to left, over every row of `len` values of
/// `num` and `den` alike: `f[x] += a^d[x]·(f[x−1] − f[x])`.
fn filter_rows(num: &mut [f32], den: &mut [f32], steps: &[f32], len: usize, ln_a: f32) {
    num.par_chunks_mut(len)
        .zip(den.par_chunks_mut(len))
        .zip(steps.par_chunks(len))
        .for_each(|((num, den), steps)| {
            let feedback: Vec<f32> = steps.iter().map(|&d| (d * ln_a).exp()).collect();
            for x in 1..len {
                let v = feedback[x];
                num[x] += v * (num[x - 1] - num[x]);
                den[x] += v * (den[x - 1] - den[x]);
            }
            for x in (0..len.saturating_sub(1)).rev() {
                let v = feedback[x + 1];
                num[x] += v * (num[x + 1] - num[x]);
                den[x] += v * (den[x + 1] - den[x]);
            }
        });
}

/// `src` (`rows` rows of `cols` values) transposed, in cache-sized tiles.
pub(super) fn transpose(src: &[f32], cols: usize, rows: usize) -> Vec<f32> {
    const TILE: usize = 32;
    let mut out = vec![0.0f32; src.len()];
    out.par_chunks_mut(TILE * rows)
        .enumerate()
        .for_each(|(tile, dst)| {
            let c0 = tile * TILE;
            let c1 = (c0 + TILE).min(cols);
            for r0 in (0..rows).step_by(TILE) {
                for c in c0..c1 {
                    let line = &mut dst[(c - c0) * rows..(c - c0 + 1) * rows];
                    for r in r0..(r0 + TILE).min(rows) {
                        line[r] = src[r * cols + c];
                    }
                }
            }
        });
    out
}

/// The textbook recursive filter, one pixel at a time with plain indexing
/// and no transposes: the reference [`regularize`]'s fast path is tested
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
        1.0 + params.sigma_space_px / params.sigma_range / max * diff
    };
    let mut f = values.to_vec();
    for i in 0..params.iterations {
        let ln_a = feedback_log(params, i);
        for y in 0..h {
            for x in 1..w {
                let v = (step((x, y), (x - 1, y)) * ln_a).exp();
                f[y * w + x] += v * (f[y * w + x - 1] - f[y * w + x]);
            }
            for x in (0..w - 1).rev() {
                let v = (step((x + 1, y), (x, y)) * ln_a).exp();
                f[y * w + x] += v * (f[y * w + x + 1] - f[y * w + x]);
            }
        }
        for x in 0..w {
            for y in 1..h {
                let v = (step((x, y), (x, y - 1)) * ln_a).exp();
                f[y * w + x] += v * (f[(y - 1) * w + x] - f[y * w + x]);
            }
            for y in (0..h - 1).rev() {
                let v = (step((x, y + 1), (x, y)) * ln_a).exp();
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
                ..Default::default()
            };
            let r = result_with(aif.clone(), depth.clone(), conf.clone());
            let fast = regularize(&r, &params).unwrap();
            let weights: Vec<f32> = conf
                .iter()
                .map(|&c| confidence_weight(c, &params))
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
