//! Gradients and edges: the 3×3 Sobel operator and Canny's detector
//! (Gaussian σ = 1.4, Sobel magnitude, non-maximum suppression, hysteresis).
//!
//! Hand-written rather than imageproc's: its `canny` took 110 ms on a 1024²
//! image here (it rounds the blurred image to u8, finds directions with
//! `atan2` per pixel and goes through per-pixel accessors) and its
//! hysteresis follows only 6 of the 8 neighbours; this one works on f32 rows
//! the compiler vectorises, follows all 8 and gives the Hough search its
//! gradients without a second pass.

use super::{invalid, is_empty, GrayImage};
use crate::error::Result;

/// Sobel derivatives of an image, row-major, edge pixels replicated at the
/// border. `gx` grows to the right, `gy` downwards (a bright-to-the-right
/// step gives `gx > 0`).
#[derive(Debug, Clone, PartialEq)]
pub struct Gradients {
    pub gx: Vec<f32>,
    pub gy: Vec<f32>,
    pub width: u32,
    pub height: u32,
}

impl Gradients {
    /// |∇I| at (x, y); 0 outside.
    pub fn magnitude(&self, x: u32, y: u32) -> f32 {
        if x >= self.width || y >= self.height {
            return 0.0;
        }
        let i = y as usize * self.width as usize + x as usize;
        self.gx[i].hypot(self.gy[i])
    }
}

/// The 3×3 Sobel gradients (unnormalised: a unit step gives 4).
pub fn sobel_gradients(image: &GrayImage) -> Gradients {
    let (w, h) = image.dimensions();
    let f: Vec<f32> = image.iter().map(|&v| v as f32).collect();
    sobel_f32(&f, w as usize, h as usize)
}

/// Sobel of a row-major f32 image, borders replicated.
pub(crate) fn sobel_f32(img: &[f32], w: usize, h: usize) -> Gradients {
    let mut gx = vec![0f32; w * h];
    let mut gy = vec![0f32; w * h];
    if w > 0 && h > 0 {
        // Per row: vertical smoothing s = a + 2b + c and difference d = c − a
        // of the rows above and below, then the horizontal passes.
        let mut s = vec![0f32; w + 2];
        let mut d = vec![0f32; w + 2];
        for y in 0..h {
            let a = &img[y.saturating_sub(1) * w..][..w];
            let b = &img[y * w..][..w];
            let c = &img[(y + 1).min(h - 1) * w..][..w];
            for x in 0..w {
                s[x + 1] = a[x] + 2.0 * b[x] + c[x];
                d[x + 1] = c[x] - a[x];
            }
            (s[0], s[w + 1], d[0], d[w + 1]) = (s[1], s[w], d[1], d[w]);
            let (ox, oy) = (&mut gx[y * w..][..w], &mut gy[y * w..][..w]);
            for x in 0..w {
                ox[x] = s[x + 2] - s[x];
                oy[x] = d[x] + 2.0 * d[x + 1] + d[x + 2];
            }
        }
    }
    Gradients {
        gx,
        gy,
        width: w as u32,
        height: h as u32,
    }
}

/// Separable Gaussian blur of a u8 image to f32, kernel radius ⌈2σ⌉ (as
/// imageproc's), borders replicated.
pub(crate) fn gaussian_f32(image: &GrayImage, sigma: f32) -> Vec<f32> {
    let (w, h) = (image.width() as usize, image.height() as usize);
    let r = (2.0 * sigma).ceil() as usize;
    let mut k: Vec<f32> = (0..=2 * r)
        .map(|i| {
            let x = i as f32 - r as f32;
            (-x * x / (2.0 * sigma * sigma)).exp()
        })
        .collect();
    let sum: f32 = k.iter().sum();
    k.iter_mut().for_each(|v| *v /= sum);
    let src = image.as_raw();
    // Vertical pass into f32 rows.
    let mut tmp = vec![0f32; w * h];
    for y in 0..h {
        let out = &mut tmp[y * w..][..w];
        for (j, &kj) in k.iter().enumerate() {
            let sy = (y + j).saturating_sub(r).min(h - 1);
            let row = &src[sy * w..][..w];
            out.iter_mut()
                .zip(row)
                .for_each(|(o, &v)| *o += kj * v as f32);
        }
    }
    // Horizontal pass through a padded row.
    let mut out = vec![0f32; w * h];
    let mut pad = vec![0f32; w + 2 * r];
    for y in 0..h {
        let row = &tmp[y * w..][..w];
        pad[r..r + w].copy_from_slice(row);
        for i in 0..r {
            pad[i] = row[0];
            pad[r + w + i] = row[w - 1];
        }
        let o = &mut out[y * w..][..w];
        for (i, &ki) in k.iter().enumerate() {
            o.iter_mut()
                .zip(&pad[i..i + w])
                .for_each(|(o, &v)| *o += ki * v);
        }
    }
    out
}

/// Canny edges (255 on an edge, 0 elsewhere): the image blurred with
/// σ = 1.4, the L2 magnitude of its Sobel gradients thinned by non-maximum
/// suppression across the gradient direction (quantised to 0°, 45°, 90°,
/// 135°; a pixel equal to a neighbour stays), then hysteresis: pixels
/// `>= high` and the 8-connected pixels `>= low` they reach. Pixels on the
/// image border are never edges. Errors when the thresholds are not
/// finite, negative, or `low > high`. Images under 3 pixels in either
/// direction have no edge.
pub fn canny(image: &GrayImage, low: f32, high: f32) -> Result<GrayImage> {
    canny_with_gradients(image, low, high).map(|(e, _)| e)
}

/// [`canny`] and the gradients of the blurred image it used.
pub(crate) fn canny_with_gradients(
    image: &GrayImage,
    low: f32,
    high: f32,
) -> Result<(GrayImage, Gradients)> {
    if !(low.is_finite() && high.is_finite() && low >= 0.0 && low <= high) {
        return Err(invalid(format!(
            "canny: thresholds must be finite with 0 <= low <= high (low {low}, high {high})"
        )));
    }
    let (w, h) = (image.width() as usize, image.height() as usize);
    if w < 3 || h < 3 || is_empty(image) {
        return Ok((GrayImage::new(w as u32, h as u32), sobel_gradients(image)));
    }
    let g = sobel_f32(&gaussian_f32(image, 1.4), w, h);
    // sqrt of the sum vectorises; `hypot` is a libm call per pixel.
    let mag: Vec<f32> =
        g.gx.iter()
            .zip(&g.gy)
            .map(|(x, y)| (x * x + y * y).sqrt())
            .collect();

    // Non-maximum suppression; tan 22.5° splits the directions.
    const T: f32 = std::f32::consts::SQRT_2 - 1.0;
    let mut thin = vec![0f32; w * h];
    for y in 1..h - 1 {
        for x in 1..w - 1 {
            let i = y * w + x;
            let m = mag[i];
            if m < low || m == 0.0 {
                continue;
            }
            let (gx, gy) = (g.gx[i], g.gy[i]);
            let (ax, ay) = (gx.abs(), gy.abs());
            let (a, b) = if ay <= T * ax {
                (i - 1, i + 1)
            } else if ax <= T * ay {
                (i - w, i + w)
            } else if (gx > 0.0) == (gy > 0.0) {
                (i - w - 1, i + w + 1)
            } else {
                (i - w + 1, i + w - 1)
            };
            if m >= mag[a] && m >= mag[b] {
                thin[i] = m;
            }
        }
    }

    // Hysteresis from the strong pixels, 8-connected.
    let mut out = vec![0u8; w * h];
    let mut stack = Vec::new();
    for i in 0..w * h {
        if thin[i] < high || out[i] != 0 || thin[i] == 0.0 {
            continue;
        }
        out[i] = 255;
        stack.push(i);
        while let Some(p) = stack.pop() {
            for n in [
                p - w - 1,
                p - w,
                p - w + 1,
                p - 1,
                p + 1,
                p + w - 1,
                p + w,
                p + w + 1,
            ] {
                // `thin` is 0 on the border, so n never leaves the image
                // from a pixel that passed (border pixels are never pushed).
                if out[n] == 0 && thin[n] >= low && thin[n] > 0.0 {
                    out[n] = 255;
                    stack.push(n);
                }
            }
        }
    }
    let edges = GrayImage::from_raw(w as u32, h as u32, out).unwrap_or_default();
    Ok((edges, g))
}
