//! Halo suppression for [`regularize`](super::regularize): where a near
//! object's blur beat the sharp background behind it, the argmax gives the
//! background the near object's depth with high confidence, in a band as
//! wide as the focus window beside every strong edge. In that band the AIF
//! itself is weak (it shows the background out of focus) next to a much
//! stronger edge; as focus-stack's depth map does (its `--halo-radius`), a
//! pixel whose own gradient is under half the strongest within the radius
//! lends no weight, so the filter fills it from beyond the band.

use rayon::prelude::*;

use crate::frame::Frame;

/// Per pixel `clamp(2·g/g_max − 1, 0, 1)`, with `g` the AIF's luma gradient
/// `|I(x+1) − I(x−1)| + |I(y+1) − I(y−1)|` averaged over 3×3 and `g_max` its
/// maximum over the (2R+1)² square around the pixel; 1 where `g_max` is 0.
pub fn halo_weights(aif: &Frame, radius: usize) -> Vec<f32> {
    let (w, h) = (aif.width() as usize, aif.height() as usize);
    let view = aif.view();
    let luma = |x: usize, y: usize| view.focus_value(y * w + x) as f32;
    let mut g = vec![0.0f32; w * h];
    g.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        let (yu, yd) = (y.saturating_sub(1), (y + 1).min(h - 1));
        for (x, v) in row.iter_mut().enumerate() {
            let (xl, xr) = (x.saturating_sub(1), (x + 1).min(w - 1));
            *v = (luma(xr, y) - luma(xl, y)).abs() + (luma(x, yd) - luma(x, yu)).abs();
        }
    });
    let g = box3(&g, w, h);
    let rows_max = sliding_max_rows(&g, w, radius);
    let g_max = transpose_apply(&rows_max, w, h, |t| sliding_max_rows(t, h, radius));
    g.par_iter()
        .zip(&g_max)
        .map(|(&g, &m)| {
            if m > 0.0 {
                (2.0 * g / m - 1.0).clamp(0.0, 1.0)
            } else {
                1.0
            }
        })
        .collect()
}

/// The 3×3 mean (the border replicated).
fn box3(src: &[f32], w: usize, h: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; w * h];
    out.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        for (x, v) in row.iter_mut().enumerate() {
            let mut s = 0.0;
            for yy in [y.saturating_sub(1), y, (y + 1).min(h - 1)] {
                for xx in [x.saturating_sub(1), x, (x + 1).min(w - 1)] {
                    s += src[yy * w + xx];
                }
            }
            *v = s / 9.0;
        }
    });
    out
}

/// The maximum over `x − r ..= x + r` along every row of `len` values.
fn sliding_max_rows(src: &[f32], len: usize, r: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; src.len()];
    out.par_chunks_mut(len)
        .zip(src.par_chunks(len))
        .for_each(|(dst, row)| {
            for (x, v) in dst.iter_mut().enumerate() {
                let (a, b) = (x.saturating_sub(r), (x + r + 1).min(len));
                *v = row[a..b].iter().copied().fold(0.0, f32::max);
            }
        });
    out
}

/// `f` applied to the columns of `src` (`h` rows of `w`), by transposing.
fn transpose_apply(src: &[f32], w: usize, h: usize, f: impl Fn(&[f32]) -> Vec<f32>) -> Vec<f32> {
    let t = super::filter::transpose(src, w, h);
    super::filter::transpose(&f(&t), h, w)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_weak_band_beside_a_strong_edge_is_suppressed_and_flat_areas_are_not() {
        // A strong step at x = 20, weak texture from x = 22 on.
        let (w, h) = (64u32, 8u32);
        let px: Vec<u8> = (0..w * h)
            .map(|i| {
                let x = i % w;
                if x < 20 {
                    20
                } else if x < 22 {
                    220
                } else {
                    220 + (((x / 2) % 2) * 6) as u8
                }
            })
            .collect();
        let weights = halo_weights(&Frame::gray8(w, h, px).unwrap(), 8);
        let at = |x: usize| weights[3 * w as usize + x];
        assert_eq!(at(20), 1.0, "the edge itself");
        assert_eq!(at(25), 0.0, "weak texture within 8 px of the strong edge");
        assert!(at(60) > 0.5, "weak texture far from it: {}", at(60));
        assert_eq!(at(5), 1.0, "flat, no edge within the radius");
    }
}
