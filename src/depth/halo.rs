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
    let luma = luma_of(aif);
    let mut g = vec![0.0f32; w * h];
    g.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        let (up, down) = (
            &luma[y.saturating_sub(1) * w..][..w],
            &luma[(y + 1).min(h - 1) * w..][..w],
        );
        let mid = &luma[y * w..][..w];
        for (x, v) in row.iter_mut().enumerate() {
            let (xl, xr) = (x.saturating_sub(1), (x + 1).min(w - 1));
            *v = (mid[xr] - mid[xl]).abs() + (down[x] - up[x]).abs();
        }
    });
    let g = box3(&g, w, h);
    let mut g_max = g.clone();
    g_max
        .par_chunks_mut(w)
        .for_each(|row| sliding_max(row, radius));
    sliding_max_columns(&mut g_max, w, radius);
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

/// The value the focus measure sees (luma for RGB), as f32.
fn luma_of(aif: &Frame) -> Vec<f32> {
    let view = aif.view();
    (0..aif.width() as usize * aif.height() as usize)
        .into_par_iter()
        .map(|i| view.focus_value(i) as f32)
        .collect()
}

/// The 3×3 mean (the border replicated), as a vertical then a horizontal
/// sum of three.
fn box3(src: &[f32], w: usize, h: usize) -> Vec<f32> {
    let mut cols = vec![0.0f32; w * h];
    cols.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        let up = &src[y.saturating_sub(1) * w..][..w];
        let mid = &src[y * w..][..w];
        let down = &src[(y + 1).min(h - 1) * w..][..w];
        for (((v, &a), &b), &c) in row.iter_mut().zip(up).zip(mid).zip(down) {
            *v = a + b + c;
        }
    });
    let mut out = vec![0.0f32; w * h];
    out.par_chunks_mut(w)
        .zip(cols.par_chunks(w))
        .for_each(|(row, c)| {
            for (x, v) in row.iter_mut().enumerate() {
                *v = (c[x.saturating_sub(1)] + c[x] + c[(x + 1).min(w - 1)]) / 9.0;
            }
        });
    out
}

/// `line[i] = max(line[i − r ..= i + r])` in place, in O(1) per value (van
/// Herk 1992, Gil & Werman 1993: the maxima of blocks of 2r+1 from their left
/// and from their right; every window spans at most two blocks).
fn sliding_max(line: &mut [f32], r: usize) {
    let n = line.len();
    if r == 0 || n < 2 {
        return;
    }
    let block = 2 * r + 1;
    let mut from_left = vec![0.0f32; n];
    let mut from_right = vec![0.0f32; n];
    for i in 0..n {
        let v = line[i];
        from_left[i] = if i % block == 0 {
            v
        } else {
            from_left[i - 1].max(v)
        };
    }
    for i in (0..n).rev() {
        let v = line[i];
        from_right[i] = if i % block == block - 1 || i == n - 1 {
            v
        } else {
            from_right[i + 1].max(v)
        };
    }
    for (i, v) in line.iter_mut().enumerate() {
        let (a, b) = (i.saturating_sub(r), (i + r).min(n - 1));
        *v = from_right[a].max(from_left[b]);
    }
}

/// [`sliding_max`] down every column of the row-major `img` (rows of `w`),
/// a whole row at a time.
fn sliding_max_columns(img: &mut [f32], w: usize, r: usize) {
    let h = img.len() / w.max(1);
    if r == 0 || h < 2 {
        return;
    }
    let block = 2 * r + 1;
    let mut from_left = img.to_vec();
    let mut from_right = img.to_vec();
    for y in 1..h {
        if y % block != 0 {
            let (above, below) = from_left.split_at_mut(y * w);
            for (c, &p) in below[..w].iter_mut().zip(&above[(y - 1) * w..]) {
                *c = c.max(p);
            }
        }
    }
    for y in (0..h - 1).rev() {
        if y % block != block - 1 {
            let (above, below) = from_right.split_at_mut((y + 1) * w);
            for (c, &n) in above[y * w..].iter_mut().zip(&below[..w]) {
                *c = c.max(n);
            }
        }
    }
    img.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        let a = &from_right[y.saturating_sub(r) * w..][..w];
        let b = &from_left[(y + r).min(h - 1) * w..][..w];
        for ((v, &a), &b) in row.iter_mut().zip(a).zip(b) {
            *v = a.max(b);
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sliding_max_equals_the_plain_window_maximum() {
        let mut rng = crate::sim::rng::Rng::new(5);
        for (n, r) in [(1usize, 3usize), (7, 0), (10, 1), (33, 4), (64, 20), (5, 9)] {
            let line: Vec<f32> = (0..n).map(|_| rng.f64() as f32).collect();
            let want: Vec<f32> = (0..n)
                .map(|i| {
                    let (a, b) = (i.saturating_sub(r), (i + r + 1).min(n));
                    line[a..b].iter().copied().fold(f32::MIN, f32::max)
                })
                .collect();
            let mut got = line.clone();
            sliding_max(&mut got, r);
            assert_eq!(got, want, "n {n} r {r}");
        }
    }

    #[test]
    fn column_maxima_equal_the_row_maxima_of_the_transpose() {
        let mut rng = crate::sim::rng::Rng::new(9);
        let (w, h, r) = (7usize, 23usize, 3usize);
        let img: Vec<f32> = (0..w * h).map(|_| rng.f64() as f32).collect();
        let mut got = img.clone();
        sliding_max_columns(&mut got, w, r);
        for x in 0..w {
            let mut col: Vec<f32> = (0..h).map(|y| img[y * w + x]).collect();
            sliding_max(&mut col, r);
            assert!((0..h).all(|y| got[y * w + x] == col[y]), "column {x}");
        }
    }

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
