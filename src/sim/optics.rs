//! The microscope's optics: pixel size, depth of field and the defocus blur,
//! and the fast spatially cropped Gaussian blur that renders it.
//!
//! Defocus model. A point at `dz` µm from the focal plane images as a disc of
//! geometric radius `R = |dz|·tan(asin(NA/n))` (the marginal ray of the
//! objective's cone, paper B §4: a 20×/0.45 dry objective), convolved with the
//! in-focus PSF. Both are approximated by Gaussians and added in quadrature:
//! the disc by its second moment (σ = R/2), the Airy pattern by
//! σ = 0.21·λ/NA (Zhang, Zerubia & Olivo-Marin 2007), the camera pixel's area
//! by σ = 1/√12 px. The Gaussian has no ring zeros, unlike a true pillbox;
//! phase effects of transparent objects (contrast reversal, halos) are not
//! modelled: objects are amplitude masks whose in-focus appearance follows the
//! papers (see `scene`).

use crate::error::{Error, Result};

/// Objective, tube and camera geometry. Defaults: paper B §4, an Olympus
/// LUCPlanFLN 20×/0.45 in air, green light, 16 µm camera pixels (0.8 µm/px).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Optics {
    pub magnification: f64,
    /// Numerical aperture of the objective.
    pub na: f64,
    /// Refractive index between objective and specimen (1.0: a dry objective).
    pub medium_index: f64,
    pub wavelength_um: f64,
    /// The camera's physical pixel pitch in µm.
    pub camera_pixel_um: f64,
}

impl Default for Optics {
    fn default() -> Self {
        Optics {
            magnification: 20.0,
            na: 0.45,
            medium_index: 1.0,
            wavelength_um: 0.55,
            camera_pixel_um: 16.0,
        }
    }
}

impl Optics {
    pub fn validate(&self) -> Result<()> {
        let bad = |what: &str, v: f64| {
            Err(Error::InvalidParameter(format!(
                "optics: {what} = {v} is out of range"
            )))
        };
        if !(self.magnification.is_finite()
            && self.magnification > 0.0
            && self.magnification <= 1000.0)
        {
            return bad("magnification", self.magnification);
        }
        if !(self.medium_index.is_finite() && (1.0..=2.0).contains(&self.medium_index)) {
            return bad("medium_index", self.medium_index);
        }
        if !(self.na.is_finite() && self.na > 0.0 && self.na < self.medium_index) {
            return bad("na (must be below the medium index)", self.na);
        }
        if !(self.wavelength_um.is_finite() && (0.2..=2.0).contains(&self.wavelength_um)) {
            return bad("wavelength_um", self.wavelength_um);
        }
        if !(self.camera_pixel_um.is_finite()
            && self.camera_pixel_um > 0.0
            && self.camera_pixel_um <= 1000.0)
        {
            return bad("camera_pixel_um", self.camera_pixel_um);
        }
        let upp = self.um_per_px();
        if !(0.01..=100.0).contains(&upp) {
            return bad("um_per_px (camera pixel / magnification)", upp);
        }
        Ok(())
    }

    /// Pixel size in the object plane: camera pixel / magnification.
    pub fn um_per_px(&self) -> f64 {
        self.camera_pixel_um / self.magnification
    }

    /// Depth of field, the usual sum of a wave and a geometric term:
    /// `λ·n/NA² + n·e/(M·NA)` with `e` the camera pixel pitch.
    pub fn depth_of_field_um(&self) -> f64 {
        let n = self.medium_index;
        self.wavelength_um * n / (self.na * self.na)
            + n * self.camera_pixel_um / (self.magnification * self.na)
    }

    /// Geometric blur radius in µm at `dz` µm from focus: `|dz|·tan(asin(NA/n))`.
    pub fn blur_radius_um(&self, dz: f64) -> f64 {
        let s = self.na / self.medium_index;
        dz.abs() * s / (1.0 - s * s).sqrt()
    }

    /// The Gaussian σ, in pixels, of the whole PSF at `dz` µm from focus.
    pub fn sigma_px(&self, dz: f64) -> f64 {
        let upp = self.um_per_px();
        let geo = 0.5 * self.blur_radius_um(dz) / upp;
        let airy = 0.21 * self.wavelength_um / self.na / upp;
        (geo * geo + airy * airy + 1.0 / 12.0).sqrt()
    }
}

/// A rectangle of the image, in pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Rect {
    pub x0: usize,
    pub y0: usize,
    pub w: usize,
    pub h: usize,
}

impl Rect {
    pub fn is_empty(&self) -> bool {
        self.w == 0 || self.h == 0
    }

    /// The smallest rectangle holding both.
    pub fn union(&self, o: &Rect) -> Rect {
        if self.is_empty() {
            return *o;
        }
        if o.is_empty() {
            return *self;
        }
        let x0 = self.x0.min(o.x0);
        let y0 = self.y0.min(o.y0);
        let x1 = (self.x0 + self.w).max(o.x0 + o.w);
        let y1 = (self.y0 + self.h).max(o.y0 + o.h);
        Rect {
            x0,
            y0,
            w: x1 - x0,
            h: y1 - y0,
        }
    }
}

/// A patch of a W×H image: `data` covers `rect` row-major; the image is zero
/// outside it. Beyond the image's edges the edge pixels repeat (the crate's
/// clamp rule), so a specimen that fills the view stays filled under blur.
#[derive(Debug, Clone, Default)]
pub struct Patch {
    pub rect: Rect,
    pub data: Vec<f32>,
}

/// Radius and end-tap weight of one "extended box" pass (Gwosdek et al.
/// 2011) of variance `v`: weights 1 on |j| ≤ r and α on |j| = r+1, which makes
/// σ continuous (plain boxes jump in steps, which would put plateaus in the
/// focus curves).
fn extended_box(v: f64) -> (usize, f64) {
    let mut r = ((-1.0 + (1.0 + 12.0 * v).sqrt()) / 2.0).floor().max(0.0) as usize;
    while ((r + 1) * (r + 2)) as f64 / 3.0 <= v {
        r += 1;
    }
    while r > 0 && (r * (r + 1)) as f64 / 3.0 > v {
        r -= 1;
    }
    let rf = r as f64;
    let alpha =
        (2.0 * rf + 1.0) * (v - rf * (rf + 1.0) / 3.0) / (2.0 * ((rf + 1.0) * (rf + 1.0) - v));
    (r, alpha.clamp(0.0, 1.0))
}

/// Number of extended-box passes per axis: three give a close Gaussian.
const PASSES: usize = 3;

/// The pass parameters for a Gaussian of `sigma` px. All passes together
/// reach `PASSES·(r + 1)` px beyond their input.
fn passes(sigma: f64) -> [(usize, f64); PASSES] {
    [extended_box(sigma * sigma / PASSES as f64); PASSES]
}

/// One extended-box pass over a line of global length `n` whose values are
/// `src` on `[a, a+len)`, zero elsewhere inside `[0, n)` and the edge value
/// beyond. Writes the output, which covers `[a', b')`, into `out`; returns `a'`.
fn box_line(
    src: &[f32],
    a: usize,
    n: usize,
    r: usize,
    alpha: f64,
    ext: &mut Vec<f32>,
    out: &mut Vec<f32>,
) -> usize {
    let len = src.len();
    let a_out = a.saturating_sub(r + 1);
    let b_out = (a + len + r + 1).min(n);
    // ext[k] holds the value at global index (a_out − r − 1 + k); indices
    // below 0 or from n on repeat the edge pixel.
    let base = a_out as isize - r as isize - 1;
    let ext_len = (b_out - a_out) + 2 * r + 3;
    ext.clear();
    ext.resize(ext_len, 0.0);
    let at = |g: isize| (g - base) as usize;
    ext[at(a as isize)..at(a as isize) + len].copy_from_slice(src);
    if base < 0 {
        let v = if a == 0 { src[0] } else { 0.0 };
        ext[..at(0)].fill(v);
    }
    let end = base + ext_len as isize;
    if end > n as isize {
        let v = if a + len == n { src[len - 1] } else { 0.0 };
        ext[at(n as isize)..].fill(v);
    }
    let inv_w = 1.0 / (2.0 * r as f64 + 1.0 + 2.0 * alpha);
    out.clear();
    let mut s: f64 = ext[1..2 * r + 2].iter().map(|&v| v as f64).sum();
    for i in 0..b_out - a_out {
        // The output at global a_out + i: window ext[i+1 ..= i+2r+1], end taps ext[i], ext[i+2r+2].
        let (lo, hi) = (ext[i] as f64, ext[i + 2 * r + 2] as f64);
        out.push(((s + alpha * (lo + hi)) * inv_w) as f32);
        s += hi - ext[i + 1] as f64;
    }
    a_out
}

/// The vertical twin of [`box_line`], over whole rows at once so the inner
/// loop runs along memory and vectorises.
fn box_columns(src: &Patch, n: usize, r: usize, alpha: f64) -> Patch {
    let Rect { x0, y0, w, h } = src.rect;
    let a_out = y0.saturating_sub(r + 1);
    let b_out = (y0 + h + r + 1).min(n);
    let row = |j: isize| -> Option<&[f32]> {
        let j = j.clamp(0, n as isize - 1) as usize;
        (j >= y0 && j < y0 + h).then(|| &src.data[(j - y0) * w..(j - y0 + 1) * w])
    };
    let inv_w = 1.0 / (2.0 * r as f64 + 1.0 + 2.0 * alpha);
    let mut s = vec![0.0f64; w];
    let ri = r as isize;
    for j in a_out as isize - ri..=a_out as isize + ri {
        if let Some(rw) = row(j) {
            s.iter_mut().zip(rw).for_each(|(s, &v)| *s += v as f64);
        }
    }
    let mut data = Vec::with_capacity(w * (b_out - a_out));
    let mut line = vec![0.0f64; w];
    for i in a_out as isize..b_out as isize {
        line.copy_from_slice(&s);
        for j in [i - ri - 1, i + ri + 1] {
            if let Some(rw) = row(j) {
                line.iter_mut()
                    .zip(rw)
                    .for_each(|(l, &v)| *l += alpha * v as f64);
            }
        }
        data.extend(line.iter().map(|&v| (v * inv_w) as f32));
        if let Some(rw) = row(i + ri + 1) {
            s.iter_mut().zip(rw).for_each(|(s, &v)| *s += v as f64);
        }
        if let Some(rw) = row(i - ri) {
            s.iter_mut().zip(rw).for_each(|(s, &v)| *s -= v as f64);
        }
    }
    Patch {
        rect: Rect {
            x0,
            y0: a_out,
            w,
            h: b_out - a_out,
        },
        data,
    }
}

/// Gaussian blur of σ px (three extended-box passes per axis, O(1) per pixel
/// whatever σ) of a patch of a `width`×`height` image; the result covers the
/// patch grown by the blur's reach, cropped to the image.
pub fn blur(src: &Patch, sigma: f64, width: usize, height: usize) -> Patch {
    if src.rect.is_empty() {
        return src.clone();
    }
    let p = passes(sigma.max(0.0));
    let (mut ext, mut a, mut b) = (Vec::new(), Vec::new(), Vec::new());
    // Horizontal passes, all three on one row at a time.
    let Rect { x0, y0, w, h } = src.rect;
    let mut data = Vec::new();
    let mut rect = src.rect;
    for y in 0..h {
        a.clear();
        a.extend_from_slice(&src.data[y * w..(y + 1) * w]);
        let mut start = x0;
        for &(r, alpha) in &p {
            start = box_line(&a, start, width, r, alpha, &mut ext, &mut b);
            std::mem::swap(&mut a, &mut b);
        }
        rect = Rect {
            x0: start,
            y0,
            w: a.len(),
            h,
        };
        data.extend_from_slice(&a);
    }
    let mut cur = Patch { rect, data };
    for &(r, alpha) in &p {
        cur = box_columns(&cur, height, r, alpha);
    }
    cur
}

/// Halves a patch of a `w`×`h` image (2×2 means; indices beyond the image
/// repeat its edge, as in [`blur`]). Pixel `I` of the result is centred
/// where pixels `2I` and `2I+1` meet.
pub fn downsample2(src: &Patch, w: usize, h: usize) -> Patch {
    let Rect {
        x0,
        y0,
        w: pw,
        h: ph,
    } = src.rect;
    if src.rect.is_empty() {
        return Patch::default();
    }
    let (cx0, cy0) = (x0 / 2, y0 / 2);
    let (cx1, cy1) = ((x0 + pw).div_ceil(2), (y0 + ph).div_ceil(2));
    let at = |x: usize, y: usize| -> f32 {
        let (x, y) = (x.min(w - 1), y.min(h - 1));
        if x >= x0 && x < x0 + pw && y >= y0 && y < y0 + ph {
            src.data[(y - y0) * pw + x - x0]
        } else {
            0.0
        }
    };
    let mut data = Vec::with_capacity((cx1 - cx0) * (cy1 - cy0));
    for cy in cy0..cy1 {
        for cx in cx0..cx1 {
            let (x, y) = (2 * cx, 2 * cy);
            data.push(0.25 * (at(x, y) + at(x + 1, y) + at(x, y + 1) + at(x + 1, y + 1)));
        }
    }
    Patch {
        rect: Rect {
            x0: cx0,
            y0: cy0,
            w: cx1 - cx0,
            h: cy1 - cy0,
        },
        data,
    }
}

/// Variance (px²) that averaging down by `f = 2^L` and interpolating back up
/// bilinearly add to whatever is blurred in between: `(f² − 1)/12` for the
/// means, `f²/6` for the interpolation tent.
pub fn pyramid_variance(f: usize) -> f64 {
    let f = f as f64;
    (3.0 * f * f - 1.0) / 12.0
}

/// Adds the bilinear upsampling (factor `f`) of a `(wc, hc)` coarse image,
/// nonzero only inside `rect`, to the `(w, h)` fine image `fine`; returns the
/// fine rectangle touched. Coarse pixel `I` is centred on fine coordinate
/// `I·f + (f−1)/2`; beyond the coarse image its edge repeats.
pub fn upsample_add(
    coarse: &[f32],
    (wc, hc): (usize, usize),
    rect: Rect,
    f: usize,
    fine: &mut [f32],
    (w, h): (usize, usize),
) -> Rect {
    if rect.is_empty() {
        return Rect::default();
    }
    let half = (f as f64 - 1.0) / 2.0;
    // Fine pixels whose interpolation reads a coarse pixel inside `rect`.
    let span = |lo: usize, len: usize, n: usize| {
        let a = (lo.saturating_sub(1) * f).min(n);
        let b = ((lo + len + 1) * f).min(n);
        (a, b)
    };
    let (fx0, fx1) = span(rect.x0, rect.w, w);
    let (fy0, fy1) = span(rect.y0, rect.h, h);
    // Reading coarse pixels outside the image repeats the edge ones, so
    // extend to the image edge where `rect` touches it.
    let (fx0, fx1) = (
        if rect.x0 == 0 { 0 } else { fx0 },
        if rect.x0 + rect.w == wc { w } else { fx1 },
    );
    let (fy0, fy1) = (
        if rect.y0 == 0 { 0 } else { fy0 },
        if rect.y0 + rect.h == hc { h } else { fy1 },
    );
    let tap = |i: usize, n: usize| -> (usize, usize, f32) {
        let u = (i as f64 - half) / f as f64;
        let i0 = u.floor();
        let t = (u - i0) as f32;
        let clamp = |v: f64| v.clamp(0.0, n as f64 - 1.0) as usize;
        (clamp(i0), clamp(i0 + 1.0), t)
    };
    let xt: Vec<(usize, usize, f32)> = (fx0..fx1).map(|x| tap(x, wc)).collect();
    let mut row_a = vec![0.0f32; fx1 - fx0];
    let mut row_b = vec![0.0f32; fx1 - fx0];
    let mut rows = (usize::MAX, usize::MAX);
    let interp_row = |cy: usize, out: &mut [f32]| {
        let r = &coarse[cy * wc..(cy + 1) * wc];
        for (o, &(a, b, t)) in out.iter_mut().zip(&xt) {
            *o = r[a] + (r[b] - r[a]) * t;
        }
    };
    for y in fy0..fy1 {
        let (a, b, t) = tap(y, hc);
        if rows != (a, b) {
            interp_row(a, &mut row_a);
            interp_row(b, &mut row_b);
            rows = (a, b);
        }
        let dst = &mut fine[y * w + fx0..y * w + fx1];
        for ((d, &p), &q) in dst.iter_mut().zip(&row_a).zip(&row_b) {
            *d += p + (q - p) * t;
        }
    }
    Rect {
        x0: fx0,
        y0: fy0,
        w: fx1 - fx0,
        h: fy1 - fy0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn impulse(n: usize) -> Patch {
        Patch {
            rect: Rect {
                x0: n / 2,
                y0: n / 2,
                w: 1,
                h: 1,
            },
            data: vec![1.0],
        }
    }

    /// Second moment along x of a blurred impulse.
    fn measured_sigma(p: &Patch, c: f64) -> f64 {
        let (mut s, mut m2) = (0.0, 0.0);
        for y in 0..p.rect.h {
            for x in 0..p.rect.w {
                let v = p.data[y * p.rect.w + x] as f64;
                let dx = (p.rect.x0 + x) as f64 - c;
                s += v;
                m2 += v * dx * dx;
            }
        }
        (m2 / s).sqrt()
    }

    #[test]
    fn blur_hits_its_sigma_and_keeps_mass() {
        for &sigma in &[0.3, 0.5, 1.0, 1.7, 3.2, 7.5, 12.0] {
            let out = blur(&impulse(201), sigma, 201, 201);
            let mass: f64 = out.data.iter().map(|&v| v as f64).sum();
            assert!((mass - 1.0).abs() < 1e-5, "σ {sigma}: mass {mass}");
            let got = measured_sigma(&out, 100.0);
            assert!(
                (got - sigma).abs() < 1e-3 * sigma.max(1.0),
                "σ {sigma}: measured {got}"
            );
        }
    }

    #[test]
    fn blurring_a_patch_equals_blurring_the_whole_image() {
        let (w, h) = (40, 30);
        let patch = Patch {
            rect: Rect {
                x0: 3,
                y0: 20,
                w: 9,
                h: 10,
            },
            data: (0..90).map(|i| ((i * 37) % 11) as f32 - 5.0).collect(),
        };
        let mut full = Patch {
            rect: Rect { x0: 0, y0: 0, w, h },
            data: vec![0.0; w * h],
        };
        for y in 0..10 {
            for x in 0..9 {
                full.data[(20 + y) * w + 3 + x] = patch.data[y * 9 + x];
            }
        }
        for sigma in [0.4, 1.3, 2.9, 6.0] {
            let a = blur(&patch, sigma, w, h);
            let b = blur(&full, sigma, w, h);
            for y in 0..h {
                for x in 0..w {
                    let inside = x >= a.rect.x0
                        && x < a.rect.x0 + a.rect.w
                        && y >= a.rect.y0
                        && y < a.rect.y0 + a.rect.h;
                    let va = if inside {
                        a.data[(y - a.rect.y0) * a.rect.w + x - a.rect.x0]
                    } else {
                        0.0
                    };
                    assert!(
                        (va - b.data[y * w + x]).abs() < 1e-5,
                        "σ {sigma} at ({x}, {y})"
                    );
                }
            }
        }
    }

    #[test]
    fn pyramid_round_trip_adds_its_variance() {
        // An impulse averaged down by 4, then interpolated up: its second
        // moment matches pyramid_variance on average over phases.
        let (w, h) = (64, 64);
        let mut total = 0.0;
        for phase in 0..4 {
            let mut p = Patch {
                rect: Rect {
                    x0: 30 + phase,
                    y0: 30,
                    w: 1,
                    h: 1,
                },
                data: vec![1.0],
            };
            p = downsample2(&downsample2(&p, w, h), w / 2, h / 2);
            let mut coarse = vec![0.0f32; 16 * 16];
            for y in 0..p.rect.h {
                for x in 0..p.rect.w {
                    coarse[(p.rect.y0 + y) * 16 + p.rect.x0 + x] = p.data[y * p.rect.w + x];
                }
            }
            let mut fine = vec![0.0f32; w * h];
            upsample_add(&coarse, (16, 16), p.rect, 4, &mut fine, (w, h));
            let (mut s, mut m1, mut m2) = (0.0f64, 0.0f64, 0.0f64);
            for y in 0..h {
                for x in 0..w {
                    let v = fine[y * w + x] as f64;
                    s += v;
                    m1 += v * x as f64;
                    m2 += v * (x as f64) * (x as f64);
                }
            }
            assert!((s - 1.0).abs() < 1e-5, "mass {s}");
            // Binning shifts the impulse by up to (f − 1)/2: that shift is the
            // "means" part of the variance, so measure about the true place.
            let c = (30 + phase) as f64;
            assert!(
                (m1 / s - c).abs() <= 1.5 + 1e-6,
                "phase {phase}: centre {}",
                m1 / s
            );
            total += m2 / s - 2.0 * c * m1 / s + c * c;
        }
        let var = total / 4.0;
        assert!(
            (var - pyramid_variance(4)).abs() < 0.2 * pyramid_variance(4),
            "{var} vs {}",
            pyramid_variance(4)
        );
    }

    #[test]
    fn blur_keeps_a_filled_image_filled() {
        // A constant image stays constant: the edges repeat beyond the border.
        let src = Patch {
            rect: Rect {
                x0: 0,
                y0: 0,
                w: 20,
                h: 10,
            },
            data: vec![0.5; 200],
        };
        let out = blur(&src, 4.0, 20, 10);
        assert_eq!(out.rect, src.rect);
        assert!(out.data.iter().all(|&v| (v - 0.5).abs() < 1e-6));
    }

    #[test]
    fn sigma_grows_with_defocus() {
        let o = Optics::default();
        assert!((o.um_per_px() - 0.8).abs() < 1e-12);
        let s0 = o.sigma_px(0.0);
        assert!(s0 > 0.3 && s0 < 0.6, "in-focus σ {s0}");
        assert!(o.sigma_px(5.0) > s0 && o.sigma_px(20.0) > o.sigma_px(5.0));
        assert_eq!(o.sigma_px(-7.0), o.sigma_px(7.0));
        let dof = o.depth_of_field_um();
        assert!(dof > 3.0 && dof < 6.0, "DOF {dof}");
    }
}
