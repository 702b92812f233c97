//! Halos at depth edges: how far from a near object's edge an AIF's error
//! stays raised, and how much of the far side's fine detail it loses there.
//!
//! The near layer is found in the truth depth: a pixel is on the near side
//! of a depth edge when one of its 4-neighbours lies more than 2 planes
//! deeper (lower z). Every other pixel is assigned the nearest such edge
//! pixel by an exact Euclidean distance transform (Felzenszwalb &
//! Huttenlocher 2012, with the nearest pixel carried along); it is on the
//! background side of that edge when it lies more than 2 planes below the
//! edge pixel. Over the background side, at distances 1..=40 px (rounded to
//! bins of 1 px):
//!
//! - the error profile: the mean |AIF − truth AIF| per bin;
//! - `halo_width_px`: the last distance whose error, smoothed over 3 bins
//!   (a running mean), exceeds 1.5× the far-field error (the mean over
//!   30..=40 px); 0 when none does. The halo covers distances
//!   `1..=halo_width_px`; the smoothing can add one px to a sharp-ended one;
//! - `contrast_loss`: 1 − std(high-pass of the AIF) / std(high-pass of the
//!   truth AIF) over the near band 1..=10 px, the high-pass being a pixel
//!   minus its 3×3 mean (edges clamped): 0 when the detail is all there, 1
//!   when it is washed out, negative when the AIF adds structure (noise
//!   counts: `far_contrast_loss`, the same over the far field, is the
//!   reference);
//! - `near_psnr_db` / `far_psnr_db`: PSNR over the near band and over the far
//!   field 30..=40 px (peak `max_value`, `INFINITY` — JSON `null` — when exact).
//!
//! Results are used in docs/accuracy.md's halo section.

use super::{same_shape, values};
use crate::error::{Error, Result};
use crate::frame::Frame;
use crate::sim::Truth;

/// The farthest distance from a depth edge scored, px.
pub const MAX_DISTANCE_PX: usize = 40;
/// The near band (contrast loss, near PSNR), px from the edge.
pub const NEAR_BAND_PX: (usize, usize) = (1, 10);
/// The far field (the reference error, far PSNR), px from the edge.
pub const FAR_BAND_PX: (usize, usize) = (30, 40);
/// Pixels [`halo_for_truth`] wants in the near band and in the far field
/// before it reports a halo.
pub const MIN_BAND_PIXELS: usize = 500;

/// An AIF's halo at the truth's depth edges (see the module docs).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct HaloScores {
    /// The halo covers distances `1..=halo_width_px` from the near edge.
    pub halo_width_px: u32,
    /// 1 − std(AIF high-pass) / std(truth high-pass) over the near band.
    pub contrast_loss: f64,
    /// The same over the far field (30..=40 px): what noise or denoising
    /// alone makes of the ratio, the reference for `contrast_loss`.
    pub far_contrast_loss: f64,
    /// PSNR over the near band (1..=10 px), dB.
    pub near_psnr_db: f64,
    /// PSNR over the far field (30..=40 px), dB.
    pub far_psnr_db: f64,
    /// Mean |AIF − truth| over the far field (the halo threshold is 1.5×).
    pub far_error: f64,
    /// Background-side pixels in the near band and in the far field.
    pub near_pixels: usize,
    pub far_pixels: usize,
    /// Mean |AIF − truth| at distance `d` = 1..=40 px (index `d − 1`; NaN,
    /// JSON `null`, for an empty bin).
    pub error_profile: Vec<f64>,
}

impl HaloScores {
    /// Whether both bands hold at least [`MIN_BAND_PIXELS`] pixels.
    pub fn is_measurable(&self) -> bool {
        self.near_pixels >= MIN_BAND_PIXELS && self.far_pixels >= MIN_BAND_PIXELS
    }
}

/// The halo of `aif` against `truth_aif` at the depth edges of
/// `truth_depth` (µm per pixel, non-finite where unknown), edges being jumps
/// of more than 2 planes of `plane_um`; `max_value` is the PSNR's peak.
pub fn halo_scores(
    aif: &Frame,
    truth_aif: &Frame,
    truth_depth: &[f32],
    plane_um: f64,
    max_value: f64,
) -> Result<HaloScores> {
    same_shape(aif, truth_aif)?;
    let (w, h) = (truth_aif.width() as usize, truth_aif.height() as usize);
    if truth_depth.len() != w * h {
        return Err(Error::BufferLength {
            want: w * h,
            got: truth_depth.len(),
        });
    }
    if !(plane_um.is_finite() && plane_um > 0.0) {
        return Err(Error::InvalidParameter(format!(
            "halo: plane spacing {plane_um} µm"
        )));
    }
    let jump = 2.0 * plane_um;
    let z = |i: usize| truth_depth[i] as f64;
    let seed: Vec<bool> = (0..w * h)
        .map(|i| {
            let (x, y) = (i % w, i / w);
            let zi = z(i);
            zi.is_finite()
                && [
                    (x > 0).then(|| i - 1),
                    (x + 1 < w).then(|| i + 1),
                    (y > 0).then(|| i - w),
                    (y + 1 < h).then(|| i + w),
                ]
                .into_iter()
                .flatten()
                .any(|q| z(q).is_finite() && zi - z(q) > jump)
        })
        .collect();
    let nearest = nearest_seed(&seed, w, h);
    // The background-side bin (distance, px) of every pixel; 0: not scored.
    let bin: Vec<usize> = (0..w * h)
        .map(|i| {
            let (d2, s) = nearest[i];
            if s == usize::MAX || !z(i).is_finite() || z(i) >= z(s) - jump {
                return 0;
            }
            let d = d2.sqrt().round() as usize;
            if d <= MAX_DISTANCE_PX {
                d
            } else {
                0
            }
        })
        .collect();
    let (a, t) = (values(aif), values(truth_aif));
    let mut sum = vec![0.0; MAX_DISTANCE_PX + 1];
    let mut count = vec![0usize; MAX_DISTANCE_PX + 1];
    for i in 0..w * h {
        if bin[i] > 0 {
            sum[bin[i]] += (a[i] - t[i]).abs();
            count[bin[i]] += 1;
        }
    }
    let profile: Vec<f64> = (1..=MAX_DISTANCE_PX)
        .map(|d| {
            if count[d] == 0 {
                f64::NAN
            } else {
                sum[d] / count[d] as f64
            }
        })
        .collect();
    let in_band = |b: usize, (lo, hi): (usize, usize)| (lo..=hi).contains(&b);
    let band_sum = |r: (usize, usize)| (r.0..=r.1).map(|d| (sum[d], count[d]));
    let (far_sum, far_pixels) = band_sum(FAR_BAND_PX).fold((0.0, 0), |x, y| (x.0 + y.0, x.1 + y.1));
    let near_pixels: usize = band_sum(NEAR_BAND_PX).map(|x| x.1).sum();
    let far_error = if far_pixels == 0 {
        f64::NAN
    } else {
        far_sum / far_pixels as f64
    };
    // The last bin whose 3-bin running mean exceeds the threshold.
    let threshold = 1.5 * far_error;
    let halo_width_px = (1..=MAX_DISTANCE_PX)
        .rev()
        .find(|&d| {
            let near: Vec<f64> = (d.saturating_sub(1).max(1)..=(d + 1).min(MAX_DISTANCE_PX))
                .map(|k| profile[k - 1])
                .filter(|v| v.is_finite())
                .collect();
            !near.is_empty() && near.iter().sum::<f64>() / near.len() as f64 > threshold
        })
        .unwrap_or(0) as u32;
    let psnr_over = |r: (usize, usize)| {
        let (mut se, mut n) = (0.0, 0usize);
        for i in (0..w * h).filter(|&i| in_band(bin[i], r)) {
            se += (a[i] - t[i]) * (a[i] - t[i]);
            n += 1;
        }
        match n {
            0 => f64::NAN,
            _ if se == 0.0 => f64::INFINITY,
            _ => 10.0 * (max_value * max_value * n as f64 / se).log10(),
        }
    };
    let loss = |r: (usize, usize)| {
        let at: Vec<usize> = (0..w * h).filter(|&i| in_band(bin[i], r)).collect();
        let (sa, st) = (high_pass_std(&a, w, h, &at), high_pass_std(&t, w, h, &at));
        if st > 0.0 {
            1.0 - sa / st
        } else {
            f64::NAN
        }
    };
    Ok(HaloScores {
        halo_width_px: if far_pixels == 0 { 0 } else { halo_width_px },
        contrast_loss: loss(NEAR_BAND_PX),
        far_contrast_loss: loss(FAR_BAND_PX),
        near_psnr_db: psnr_over(NEAR_BAND_PX),
        far_psnr_db: psnr_over(FAR_BAND_PX),
        far_error,
        near_pixels,
        far_pixels,
        error_profile: profile,
    })
}

/// [`halo_scores`] of `aif` at the depth edges of `truth`'s depth over its
/// mask, when both bands hold at least [`MIN_BAND_PIXELS`] pixels (the
/// occlusion scene); `None` otherwise.
pub fn halo_for_truth(truth: &Truth, aif: &Frame) -> Result<Option<HaloScores>> {
    let depth: Vec<f32> = truth
        .depth_um
        .iter()
        .zip(&truth.depth_mask)
        .map(|(&z, &m)| if m { z } else { f32::NAN })
        .collect();
    let h = halo_scores(
        aif,
        &truth.aif,
        &depth,
        truth.plane_um,
        truth.max_value() as f64,
    )?;
    Ok(h.is_measurable().then_some(h))
}

/// The standard deviation of `v` minus its 3×3 mean (edges clamped) over the
/// pixels `at`; NaN when `at` is empty.
fn high_pass_std(v: &[f64], w: usize, h: usize, at: &[usize]) -> f64 {
    if at.is_empty() {
        return f64::NAN;
    }
    let hp = |i: usize| {
        let (x, y) = ((i % w) as isize, (i / w) as isize);
        let mut s = 0.0;
        for dy in -1..=1 {
            for dx in -1..=1 {
                let xx = (x + dx).clamp(0, w as isize - 1) as usize;
                let yy = (y + dy).clamp(0, h as isize - 1) as usize;
                s += v[yy * w + xx];
            }
        }
        v[i] - s / 9.0
    };
    let vals: Vec<f64> = at.iter().map(|&i| hp(i)).collect();
    let mean = vals.iter().sum::<f64>() / vals.len() as f64;
    (vals.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / vals.len() as f64).sqrt()
}

/// For every pixel, the squared Euclidean distance to the nearest `seed`
/// pixel and that pixel's index (`usize::MAX`, distance ∞, when there is no
/// seed): an exact distance transform, a nearest-seed pass down each column
/// and the lower envelope of parabolas along each row (Felzenszwalb &
/// Huttenlocher), carrying the nearest seed along.
fn nearest_seed(seed: &[bool], w: usize, h: usize) -> Vec<(f64, usize)> {
    const NONE: usize = usize::MAX;
    // The row of the nearest seed in each pixel's column.
    let mut col = vec![NONE; w * h];
    for x in 0..w {
        let mut last = NONE;
        for y in 0..h {
            if seed[y * w + x] {
                last = y;
            }
            col[y * w + x] = last;
        }
        let mut next = NONE;
        for y in (0..h).rev() {
            if seed[y * w + x] {
                next = y;
            }
            let cur = col[y * w + x];
            if next != NONE && (cur == NONE || next - y < y - cur) {
                col[y * w + x] = next;
            }
        }
    }
    let mut out = vec![(f64::INFINITY, NONE); w * h];
    let mut v = vec![0usize; w];
    let mut zb = vec![0.0f64; w + 1];
    for y in 0..h {
        let f = |x: usize| match col[y * w + x] {
            NONE => f64::INFINITY,
            r => (r as f64 - y as f64).powi(2),
        };
        let g = |x: usize| f(x) + (x * x) as f64;
        let mut k: Option<usize> = None;
        for q in (0..w).filter(|&q| f(q).is_finite()) {
            let Some(mut kk) = k else {
                k = Some(0);
                v[0] = q;
                zb[0] = f64::NEG_INFINITY;
                zb[1] = f64::INFINITY;
                continue;
            };
            let mut s;
            loop {
                let p = v[kk];
                s = (g(q) - g(p)) / (2.0 * (q as f64 - p as f64));
                // zb[0] is −∞, so this stops at kk = 0 at the latest.
                if s <= zb[kk] {
                    kk -= 1;
                } else {
                    break;
                }
            }
            kk += 1;
            v[kk] = q;
            zb[kk] = s;
            zb[kk + 1] = f64::INFINITY;
            k = Some(kk);
        }
        if k.is_none() {
            continue;
        }
        let mut kk = 0;
        for x in 0..w {
            while zb[kk + 1] < x as f64 {
                kk += 1;
            }
            let p = v[kk];
            let d2 = (x as f64 - p as f64).powi(2) + f(p);
            out[y * w + x] = (d2, col[y * w + p] * w + p);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn texture(x: usize, y: usize) -> u8 {
        let mut v = (x as u64).wrapping_mul(0x9E37_79B9) ^ (y as u64).wrapping_mul(0x85EB_CA6B);
        v ^= v >> 13;
        v = v.wrapping_mul(0xC2B2_AE35);
        v ^= v >> 16;
        (40 + v % 170) as u8
    }

    fn frame(w: usize, h: usize, f: impl Fn(usize, usize) -> u8) -> Frame {
        let v = (0..h)
            .flat_map(|y| (0..w).map(move |x| (x, y)))
            .map(|(x, y)| f(x, y))
            .collect();
        Frame::gray8(w as u32, h as u32, v).unwrap()
    }

    /// A near half-plane x < 40 at 50 µm over a background at 10 µm.
    fn half_plane(w: usize, h: usize) -> Vec<f32> {
        (0..w * h)
            .map(|i| if i % w < 40 { 50.0 } else { 10.0 })
            .collect()
    }

    /// The 5×5 box mean of `texture` at (x, y), clamped.
    fn blurred(x: usize, y: usize, w: usize, h: usize) -> u8 {
        let mut s = 0u32;
        for dy in -2i64..=2 {
            for dx in -2i64..=2 {
                let xx = (x as i64 + dx).clamp(0, w as i64 - 1) as usize;
                let yy = (y as i64 + dy).clamp(0, h as i64 - 1) as usize;
                s += texture(xx, yy) as u32;
            }
        }
        (s / 25) as u8
    }

    #[test]
    fn exact_aif_has_no_halo() {
        let (w, h) = (128, 96);
        let t = frame(w, h, texture);
        let s = halo_scores(&t, &t, &half_plane(w, h), 1.0, 255.0).unwrap();
        assert_eq!(s.halo_width_px, 0);
        assert_eq!((s.contrast_loss, s.far_contrast_loss), (0.0, 0.0));
        assert_eq!(s.near_psnr_db, f64::INFINITY);
        assert_eq!(s.far_psnr_db, f64::INFINITY);
        // The background side only: x in 40..=49 is the near band.
        assert_eq!(s.near_pixels, 10 * h);
        assert_eq!(s.far_pixels, 11 * h);
        assert_eq!(s.error_profile.len(), MAX_DISTANCE_PX);
        assert!(s.error_profile.iter().all(|&e| e == 0.0));
        let json = serde_json::to_value(&s).unwrap();
        assert!(json["near_psnr_db"].is_null() && json["halo_width_px"] == 0);
    }

    #[test]
    fn blur_within_8_px_is_an_8_px_halo() {
        let (w, h) = (128, 96);
        let t = frame(w, h, texture);
        // Distances 1..=8 are x = 40..=47.
        let a = frame(w, h, |x, y| {
            if (40..48).contains(&x) {
                blurred(x, y, w, h)
            } else {
                texture(x, y)
            }
        });
        let s = halo_scores(&a, &t, &half_plane(w, h), 1.0, 255.0).unwrap();
        assert!(
            (8..=9).contains(&s.halo_width_px),
            "width {}",
            s.halo_width_px
        );
        assert!(s.contrast_loss > 0.3, "loss {}", s.contrast_loss);
        assert_eq!(s.far_contrast_loss, 0.0);
        assert!(s.near_psnr_db.is_finite() && s.far_psnr_db == f64::INFINITY);
        assert!(s.error_profile[..8].iter().all(|&e| e > 5.0));
        assert!(s.error_profile[8..].iter().all(|&e| e == 0.0));
    }

    #[test]
    fn uniform_noise_is_no_halo() {
        let (w, h) = (128, 128);
        let t = frame(w, h, texture);
        let a = frame(w, h, |x, y| {
            texture(x, y).wrapping_add((texture(y + 7, x + 3) % 7).wrapping_sub(3))
        });
        let s = halo_scores(&a, &t, &half_plane(w, h), 1.0, 255.0).unwrap();
        assert!(s.halo_width_px <= 2, "width {}", s.halo_width_px);
        assert!(s.far_error > 1.0 && s.contrast_loss.abs() < 0.1);
        assert!((s.near_psnr_db - s.far_psnr_db).abs() < 1.0);
    }

    #[test]
    fn a_ring_round_a_near_disc() {
        let (w, h) = (160, 160);
        let r2 = |x: usize, y: usize| (x as f64 - 80.0).powi(2) + (y as f64 - 80.0).powi(2);
        let depth: Vec<f32> = (0..w * h)
            .map(|i| if r2(i % w, i / w) <= 400.0 { 30.0 } else { 5.0 })
            .collect();
        let t = frame(w, h, texture);
        // Blurred out to 25.5 px from the centre: about 5 px past the rim.
        let a = frame(w, h, |x, y| {
            if r2(x, y) > 400.0 && r2(x, y) <= 25.5 * 25.5 {
                blurred(x, y, w, h)
            } else {
                texture(x, y)
            }
        });
        let s = halo_scores(&a, &t, &depth, 2.0, 255.0).unwrap();
        assert!(
            (4..=7).contains(&s.halo_width_px),
            "width {}",
            s.halo_width_px
        );
        assert!(s.contrast_loss > 0.1);
        // A jump of 25 µm is no edge at 20 µm planes.
        let s = halo_scores(&a, &t, &depth, 20.0, 255.0).unwrap();
        assert_eq!((s.near_pixels, s.far_pixels), (0, 0));
        assert!(!s.is_measurable());
    }

    #[test]
    fn the_distance_transform_is_exact() {
        let (w, h) = (37, 23);
        let seeds = [(3usize, 4usize), (30, 20), (18, 2), (5, 21)];
        let mut seed = vec![false; w * h];
        for &(x, y) in &seeds {
            seed[y * w + x] = true;
        }
        let got = nearest_seed(&seed, w, h);
        for y in 0..h {
            for x in 0..w {
                let best = seeds
                    .iter()
                    .map(|&(sx, sy)| {
                        (sx as f64 - x as f64).powi(2) + (sy as f64 - y as f64).powi(2)
                    })
                    .fold(f64::INFINITY, f64::min);
                let (d2, s) = got[y * w + x];
                assert_eq!(d2, best, "at ({x}, {y})");
                let (sx, sy) = (s % w, s / w);
                assert_eq!(
                    (sx as f64 - x as f64).powi(2) + (sy as f64 - y as f64).powi(2),
                    best
                );
            }
        }
        assert!(nearest_seed(&[false; 6], 3, 2)
            .iter()
            .all(|&(d, s)| d.is_infinite() && s == usize::MAX));
    }

    #[test]
    fn mismatches_are_errors() {
        let t = frame(16, 16, texture);
        let small = frame(8, 16, texture);
        assert!(halo_scores(&small, &t, &[0.0; 256], 1.0, 255.0).is_err());
        assert!(halo_scores(&t, &t, &[0.0; 10], 1.0, 255.0).is_err());
        assert!(halo_scores(&t, &t, &[0.0; 256], 0.0, 255.0).is_err());
    }
}
