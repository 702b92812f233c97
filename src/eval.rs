//! Accuracy of a stack result against simulator ground truth, in memory
//! (reading result files is the CLI's job).
//!
//! - AIF: PSNR and mean SSIM (Wang et al. 2004: 11×11 Gaussian window of
//!   σ = 1.5, K1 = 0.01, K2 = 0.03, edges clamped as everywhere in the crate)
//!   of the grey AIF against the truth AIF, with the truth's full range
//!   (255, 4095 or 65535) as the peak. Identical images have an infinite
//!   PSNR: it is kept as `f64::INFINITY`, which serde_json writes as `null`.
//! - Depth, over the truth's defined-depth mask: RMSE, MAE and bias
//!   (mean of estimate − truth) of the stacker's sub-plane `depth_um`, in µm
//!   and in planes (d = SWING/N); the fraction of mask pixels within one
//!   plane; the RMSE of the plane index alone (`k*·d`) and of the paper's
//!   8-bit HEIGHT (`HEIGHT·SWING/256`, paper B Eq. 1); and the RMSE over the
//!   most confident 50 % and 80 % of the mask pixels, which shows whether the
//!   confidence map ranks errors. With an empty mask the depth figures are
//!   NaN (`null` in JSON).
//! - Halos at depth edges ([`halo`]): the width and the contrast loss of an
//!   AIF's error band beside a near object's edge.

pub mod halo;

pub use halo::{halo_for_truth, halo_scores, HaloScores};

use crate::error::{Error, Result};
use crate::frame::Frame;
use crate::sim::Truth;
use crate::stack::StackResult;

/// AIF image quality.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct AifScores {
    /// PSNR in dB; `INFINITY` (JSON `null`) for identical images.
    pub psnr_db: f64,
    /// Mean SSIM in [−1, 1]; 1 for identical images.
    pub ssim: f64,
}

/// Depth accuracy over the mask.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct DepthScores {
    /// Mask pixels the figures are taken over.
    pub pixels: usize,
    pub rmse_um: f64,
    pub mae_um: f64,
    /// Mean of (estimate − truth), µm.
    pub bias_um: f64,
    pub rmse_planes: f64,
    pub mae_planes: f64,
    pub bias_planes: f64,
    /// Fraction of mask pixels with |error| ≤ one plane.
    pub within_one_plane: f64,
    /// RMSE of `index·d`, the plane choice without sub-plane refinement.
    pub index_rmse_um: f64,
    /// RMSE of the 8-bit HEIGHT map, `HEIGHT·SWING/256` (paper B Eq. 1).
    pub height_rmse_um: f64,
    /// RMSE over the 50 % most confident mask pixels.
    pub confident_50_rmse_um: f64,
    /// RMSE over the 80 % most confident mask pixels.
    pub confident_80_rmse_um: f64,
}

/// The accuracy of one stack result.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct EvalReport {
    pub width: u32,
    pub height: u32,
    pub planes: u32,
    pub swing_um: f64,
    pub plane_um: f64,
    pub aif: AifScores,
    /// The result's best depth ([`StackResult::best_depth_um`]: the
    /// regularised one when there is one) over the truth's mask.
    pub depth: DepthScores,
    /// The paper's per-pixel depth, when `depth` is the regularised one.
    pub depth_raw: Option<DepthScores>,
    /// `depth` over the pixels both the truth's mask and the result's
    /// validity mask (`mask.png`) hold.
    pub depth_trusted: Option<DepthScores>,
    /// The fraction of the image the validity mask trusts.
    pub trusted_fraction: Option<f64>,
}

/// Compares a stack result with the ground truth of the stack it came from.
pub fn evaluate(truth: &Truth, result: &StackResult) -> Result<EvalReport> {
    if result.width != truth.width || result.height != truth.height {
        return Err(Error::SizeMismatch {
            want_w: truth.width,
            want_h: truth.height,
            got_w: result.width,
            got_h: result.height,
        });
    }
    if result.planes as usize != truth.planes {
        return Err(Error::InvalidParameter(format!(
            "the result has {} planes, the truth {}",
            result.planes, truth.planes
        )));
    }
    let n = truth.width as usize * truth.height as usize;
    let lens = [
        truth.depth_um.len(),
        truth.depth_mask.len(),
        result.depth_um.len(),
        result.index.len(),
        result.height_map.len(),
        result.confidence.len(),
    ];
    if let Some(&got) = lens.iter().find(|&&l| l != n) {
        return Err(Error::BufferLength { want: n, got });
    }
    let max = truth.max_value() as f64;
    let aif = AifScores {
        psnr_db: psnr(&result.aif, &truth.aif, max)?,
        ssim: ssim(&result.aif, &truth.aif, max)?,
    };
    let plane_um = truth.plane_um;
    let swing = truth.swing_um;
    let index_um: Vec<f32> = result
        .index
        .iter()
        .map(|&k| (k as f64 * plane_um) as f32)
        .collect();
    let height_um: Vec<f32> = result
        .height_map
        .iter()
        .map(|&h| (h as f64 * swing / 256.0) as f32)
        .collect();
    let best = result.best_depth_um();
    if best.len() != n {
        return Err(Error::BufferLength {
            want: n,
            got: best.len(),
        });
    }
    let mut depth = depth_scores(
        best,
        &truth.depth_um,
        &truth.depth_mask,
        &result.confidence,
        plane_um,
    );
    depth.index_rmse_um = depth_scores(
        &index_um,
        &truth.depth_um,
        &truth.depth_mask,
        &result.confidence,
        plane_um,
    )
    .rmse_um;
    depth.height_rmse_um = depth_scores(
        &height_um,
        &truth.depth_um,
        &truth.depth_mask,
        &result.confidence,
        plane_um,
    )
    .rmse_um;
    let regularized = !result.depth_regularized_um.is_empty();
    let depth_raw = regularized.then(|| {
        let mut raw = depth_scores(
            &result.depth_um,
            &truth.depth_um,
            &truth.depth_mask,
            &result.confidence,
            plane_um,
        );
        (raw.index_rmse_um, raw.height_rmse_um) = (depth.index_rmse_um, depth.height_rmse_um);
        raw
    });
    let masked = result.trusted.len() == n;
    let depth_trusted = masked.then(|| {
        let both: Vec<bool> = truth
            .depth_mask
            .iter()
            .zip(&result.trusted)
            .map(|(&a, &b)| a && b)
            .collect();
        depth_scores(best, &truth.depth_um, &both, &result.confidence, plane_um)
    });
    let trusted_fraction =
        masked.then(|| result.trusted.iter().filter(|&&t| t).count() as f64 / n as f64);
    Ok(EvalReport {
        width: truth.width,
        height: truth.height,
        planes: result.planes,
        swing_um: swing,
        plane_um,
        aif,
        depth,
        depth_raw,
        depth_trusted,
        trusted_fraction,
    })
}

fn same_shape(a: &Frame, b: &Frame) -> Result<()> {
    if a.width() != b.width() || a.height() != b.height() {
        return Err(Error::SizeMismatch {
            want_w: b.width(),
            want_h: b.height(),
            got_w: a.width(),
            got_h: a.height(),
        });
    }
    if a.format() != b.format() {
        return Err(Error::FormatMismatch {
            want: b.format(),
            got: a.format(),
        });
    }
    Ok(())
}

fn values(f: &Frame) -> Vec<f64> {
    let v = f.view();
    (0..f.width() as usize * f.height() as usize)
        .map(|i| v.focus_value(i) as f64)
        .collect()
}

/// PSNR in dB of `a` against `b` with peak `max_value`; `INFINITY` when equal.
pub fn psnr(a: &Frame, b: &Frame, max_value: f64) -> Result<f64> {
    same_shape(a, b)?;
    let (va, vb) = (values(a), values(b));
    let mse = va
        .iter()
        .zip(&vb)
        .map(|(x, y)| (x - y) * (x - y))
        .sum::<f64>()
        / va.len() as f64;
    Ok(if mse == 0.0 {
        f64::INFINITY
    } else {
        10.0 * (max_value * max_value / mse).log10()
    })
}

/// Separable Gaussian filter (σ = 1.5, radius 5), edges clamped.
fn gauss_filter(v: &[f64], w: usize, h: usize) -> Vec<f64> {
    const R: isize = 5;
    let k: Vec<f64> = (-R..=R)
        .map(|i| (-(i * i) as f64 / (2.0 * 1.5 * 1.5)).exp())
        .collect();
    let ks: f64 = k.iter().sum();
    let k: Vec<f64> = k.iter().map(|x| x / ks).collect();
    let mut tmp = vec![0.0; w * h];
    for y in 0..h {
        for x in 0..w {
            tmp[y * w + x] = (-R..=R)
                .map(|i| {
                    k[(i + R) as usize]
                        * v[y * w + (x as isize + i).clamp(0, w as isize - 1) as usize]
                })
                .sum();
        }
    }
    let mut out = vec![0.0; w * h];
    for y in 0..h {
        for x in 0..w {
            out[y * w + x] = (-R..=R)
                .map(|i| {
                    k[(i + R) as usize]
                        * tmp[(y as isize + i).clamp(0, h as isize - 1) as usize * w + x]
                })
                .sum();
        }
    }
    out
}

/// Mean SSIM of `a` against `b` for a dynamic range of `max_value`.
pub fn ssim(a: &Frame, b: &Frame, max_value: f64) -> Result<f64> {
    same_shape(a, b)?;
    let (w, h) = (a.width() as usize, a.height() as usize);
    let (x, y) = (values(a), values(b));
    let prod = |p: &[f64], q: &[f64]| p.iter().zip(q).map(|(u, v)| u * v).collect::<Vec<f64>>();
    let mx = gauss_filter(&x, w, h);
    let my = gauss_filter(&y, w, h);
    let sxx = gauss_filter(&prod(&x, &x), w, h);
    let syy = gauss_filter(&prod(&y, &y), w, h);
    let sxy = gauss_filter(&prod(&x, &y), w, h);
    let c1 = (0.01 * max_value).powi(2);
    let c2 = (0.03 * max_value).powi(2);
    let total: f64 = (0..w * h)
        .map(|i| {
            let (ux, uy) = (mx[i], my[i]);
            let vx = sxx[i] - ux * ux;
            let vy = syy[i] - uy * uy;
            let cxy = sxy[i] - ux * uy;
            ((2.0 * ux * uy + c1) * (2.0 * cxy + c2)) / ((ux * ux + uy * uy + c1) * (vx + vy + c2))
        })
        .sum();
    Ok(total / (w * h) as f64)
}

fn rmse(errors: impl Iterator<Item = f64>) -> f64 {
    let (mut s, mut n) = (0.0, 0usize);
    for e in errors {
        s += e * e;
        n += 1;
    }
    if n == 0 {
        f64::NAN
    } else {
        (s / n as f64).sqrt()
    }
}

/// Depth errors of `estimate` against `truth` (µm) over `mask` pixels whose
/// truth is finite; `confidence` ranks pixels for the confident subsets
/// (ties broken by pixel order); `plane_um` converts to planes. The index and
/// HEIGHT figures are left NaN (see [`evaluate`]).
pub fn depth_scores(
    estimate: &[f32],
    truth: &[f32],
    mask: &[bool],
    confidence: &[f32],
    plane_um: f64,
) -> DepthScores {
    let idx: Vec<usize> = (0..truth.len().min(estimate.len()).min(mask.len()))
        .filter(|&i| mask[i] && truth[i].is_finite())
        .collect();
    let err = |i: usize| estimate[i] as f64 - truth[i] as f64;
    let n = idx.len();
    let nan = f64::NAN;
    let (mut mae, mut bias, mut within) = (nan, nan, nan);
    let rmse_um = rmse(idx.iter().map(|&i| err(i)));
    if n > 0 {
        mae = idx.iter().map(|&i| err(i).abs()).sum::<f64>() / n as f64;
        bias = idx.iter().map(|&i| err(i)).sum::<f64>() / n as f64;
        within = idx.iter().filter(|&&i| err(i).abs() <= plane_um).count() as f64 / n as f64;
    }
    let mut ranked = idx.clone();
    ranked.sort_by(|&a, &b| {
        let (ca, cb) = (
            confidence.get(a).copied().unwrap_or(0.0),
            confidence.get(b).copied().unwrap_or(0.0),
        );
        cb.total_cmp(&ca).then(a.cmp(&b))
    });
    let top = |frac: f64| {
        let k = ((n as f64 * frac).ceil() as usize).min(n);
        rmse(ranked[..k].iter().map(|&i| err(i)))
    };
    DepthScores {
        pixels: n,
        rmse_um,
        mae_um: mae,
        bias_um: bias,
        rmse_planes: rmse_um / plane_um,
        mae_planes: mae / plane_um,
        bias_planes: bias / plane_um,
        within_one_plane: within,
        index_rmse_um: nan,
        height_rmse_um: nan,
        confident_50_rmse_um: top(0.5),
        confident_80_rmse_um: top(0.8),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ramp(w: u32, h: u32, f: impl Fn(u32, u32) -> u8) -> Frame {
        let v = (0..h)
            .flat_map(|y| (0..w).map(move |x| (x, y)))
            .map(|(x, y)| f(x, y))
            .collect();
        Frame::gray8(w, h, v).unwrap()
    }

    #[test]
    fn psnr_known_values() {
        let a = ramp(16, 8, |x, y| (x * 7 + y * 3) as u8);
        assert_eq!(psnr(&a, &a, 255.0).unwrap(), f64::INFINITY);
        // A constant offset of 5: MSE 25, PSNR = 10·log10(255²/25).
        let b = ramp(16, 8, |x, y| (x * 7 + y * 3 + 5) as u8);
        let want = 10.0 * (255.0f64 * 255.0 / 25.0).log10();
        assert!((psnr(&b, &a, 255.0).unwrap() - want).abs() < 1e-12);
        // Infinity serialises as JSON null.
        let s = AifScores {
            psnr_db: f64::INFINITY,
            ssim: 1.0,
        };
        assert_eq!(
            serde_json::to_string(&s).unwrap(),
            r#"{"psnr_db":null,"ssim":1.0}"#
        );
    }

    #[test]
    fn ssim_known_values() {
        let a = ramp(32, 24, |x, y| ((x * 37 + y * 91) % 251) as u8);
        assert!((ssim(&a, &a, 255.0).unwrap() - 1.0).abs() < 1e-12);
        let inv = ramp(32, 24, |x, y| 255 - ((x * 37 + y * 91) % 251) as u8);
        assert!(
            ssim(&inv, &a, 255.0).unwrap() < 0.0,
            "an inverted image anti-correlates"
        );
        let other = ramp(32, 24, |x, y| ((x * 13 + y * 7) % 17 * 15) as u8);
        let s = ssim(&other, &a, 255.0).unwrap();
        assert!(s < 0.5 && s > -1.0, "unrelated images: {s}");
        let c = ramp(8, 8, |_, _| 1);
        assert!(ssim(&c, &a, 255.0).is_err(), "sizes must match");
    }

    #[test]
    fn depth_constant_offset() {
        let truth: Vec<f32> = (0..100).map(|i| i as f32 * 0.5).collect();
        let est: Vec<f32> = truth.iter().map(|t| t + 2.0).collect();
        let mut mask = vec![true; 100];
        mask[0] = false;
        let conf = vec![0.5; 100];
        let d = depth_scores(&est, &truth, &mask, &conf, 4.0);
        assert_eq!(d.pixels, 99);
        assert!((d.rmse_um - 2.0).abs() < 1e-6);
        assert!((d.mae_um - 2.0).abs() < 1e-6);
        assert!((d.bias_um - 2.0).abs() < 1e-6);
        assert!((d.bias_planes - 0.5).abs() < 1e-6);
        assert_eq!(d.within_one_plane, 1.0);
        let d = depth_scores(&est, &truth, &mask, &conf, 1.0);
        assert_eq!(d.within_one_plane, 0.0);
        // Negative offsets give a negative bias and the same RMSE.
        let low: Vec<f32> = truth.iter().map(|t| t - 2.0).collect();
        let d = depth_scores(&low, &truth, &mask, &conf, 4.0);
        assert!((d.bias_um + 2.0).abs() < 1e-6 && (d.rmse_um - 2.0).abs() < 1e-6);
    }

    #[test]
    fn confident_subsets_keep_the_best_ranked() {
        // Half the pixels are exact and confident, half off by 3 and unsure.
        let truth = vec![10.0f32; 10];
        let est: Vec<f32> = (0..10)
            .map(|i| if i % 2 == 0 { 10.0 } else { 13.0 })
            .collect();
        let conf: Vec<f32> = (0..10)
            .map(|i| if i % 2 == 0 { 0.9 } else { 0.1 })
            .collect();
        let d = depth_scores(&est, &truth, &[true; 10], &conf, 1.0);
        assert_eq!(d.confident_50_rmse_um, 0.0);
        // 80 %: the 5 exact and 3 wrong ones: sqrt(3·9/8).
        assert!((d.confident_80_rmse_um - (27.0f64 / 8.0).sqrt()).abs() < 1e-9);
        assert!((d.rmse_um - (4.5f64).sqrt()).abs() < 1e-9);
    }

    #[test]
    fn empty_mask_gives_nan() {
        let d = depth_scores(&[1.0], &[1.0], &[false], &[1.0], 1.0);
        assert_eq!(d.pixels, 0);
        assert!(d.rmse_um.is_nan() && d.bias_um.is_nan() && d.confident_50_rmse_um.is_nan());
    }
}
