//! Colour maps: Turbo and the colour picture of a depth map.

use crate::error::{Error, Result};
use crate::frame::Frame;

///
/// Turbo is a perceptually smooth rainbow that keeps depth ordering readable
/// at a glance. This is its published degree-5 polynomial approximation
/// (Copyright 2019 Google LLC, Apache-2.0; authors Anton Mikhailov and Ruofei
/// Du), used instead of the 256-entry table to keep the code short; it stays
/// within a few 1/255 of the table.
pub fn turbo(t: f32) -> [u8; 3] {
    const R: [f64; 6] = [
        0.135_721_38,
        4.615_392_60,
        -42.660_322_58,
        132.131_082_34,
        -152.942_393_96,
        59.286_379_43,
    ];
    const G: [f64; 6] = [
        0.091_402_61,
        2.194_188_39,
        4.842_966_58,
        -14.185_033_33,
        4.277_298_57,
        2.829_566_04,
    ];
    const B: [f64; 6] = [
        0.106_673_30,
        12.641_946_08,
        -60.582_048_36,
        110.362_767_71,
        -89.903_109_12,
        27.348_249_73,
    ];
    let t = if t.is_nan() {
        0.0
    } else {
        t.clamp(0.0, 1.0) as f64
    };
    let poly = |c: &[f64; 6]| c.iter().rev().fold(0.0, |acc, &k| acc * t + k);
    let byte = |v: f64| (v.clamp(0.0, 1.0) * 255.0).round() as u8;
    [byte(poly(&R)), byte(poly(&G)), byte(poly(&B))]
}

/// A colour picture of a depth map: [`turbo`] over `range_um` (low = blue,
/// high = red), dimmed where the confidence is low. The brightness is
/// `0.15 + 0.85·min(1, c / c99)` with `c99` the 99th percentile of the
/// confidence, so the best-textured pixels are fully bright whatever the
/// confidence scale. Non-finite depths are black.
pub fn colorize_depth(
    width: u32,
    height: u32,
    depth_um: &[f32],
    confidence: Option<&[f32]>,
    range_um: (f32, f32),
) -> Result<Frame> {
    let n = width as usize * height as usize;
    if depth_um.len() != n {
        return Err(Error::BufferLength {
            want: n,
            got: depth_um.len(),
        });
    }
    if let Some(c) = confidence {
        if c.len() != n {
            return Err(Error::BufferLength {
                want: n,
                got: c.len(),
            });
        }
    }
    let (lo, hi) = range_um;
    let span = hi - lo;
    let c99 = confidence.map(|c| percentile(c, 0.99)).unwrap_or(1.0);
    let mut rgb = Vec::with_capacity(3 * n);
    for i in 0..n {
        let d = depth_um[i];
        if !d.is_finite() {
            rgb.extend_from_slice(&[0, 0, 0]);
            continue;
        }
        let t = if span > 0.0 { (d - lo) / span } else { 0.5 };
        let gain = match confidence {
            Some(c) if c99 > 0.0 => 0.15 + 0.85 * (c[i] / c99).clamp(0.0, 1.0),
            _ => 1.0,
        };
        let px = turbo(t);
        rgb.extend(px.iter().map(|&v| (v as f32 * gain).round() as u8));
    }
    Frame::rgb8(width, height, rgb)
}

/// The `q`-quantile of the finite values (0 when there are none).
pub(super) fn percentile(values: &[f32], q: f32) -> f32 {
    let mut v: Vec<f32> = values.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return 0.0;
    }
    let k = ((v.len() - 1) as f32 * q).round() as usize;
    let (_, x, _) = v.select_nth_unstable_by(k, |a, b| a.total_cmp(b));
    *x
}
