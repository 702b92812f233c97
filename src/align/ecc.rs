//! One plane against its neighbour: the Enhanced Correlation Coefficient
//! (Evangelidis & Psarakis, "Parametric Image Alignment Using Enhanced
//! Correlation Coefficient Maximization", IEEE TPAMI 30(10), 2008), coarse
//! to fine on a pyramid, seeded by an exhaustive integer-shift search at the
//! coarsest level.
//!
//! The ECC criterion is the correlation coefficient of the zero-mean
//! template `t` and the zero-mean warped image `i(p)`; it ignores gain and
//! offset, so flicker and the slow brightness change of a sweep do not pull
//! it. Each Gauss–Newton step (paper Eq. 24–25, as OpenCV's
//! `findTransformECC` implements them) with `J` the warped gradients times
//! the warp's Jacobian, `H = JᵀJ`, `ip = Jᵀi`, `tp = Jᵀt`:
//!
//! `λ = (‖i‖² − ipᵀH⁻¹ip) / (tᵀi − tpᵀH⁻¹ip)`, `Δp = H⁻¹(λ·tp − ip)`.
//!
//! The warp's parameters are those of the model (translation: 2, similarity
//! `[[a, −b, tx], [b, a, ty]]`: 4, affine: 6) about the plane's centre, which
//! keeps `H` well conditioned.

use nalgebra::{DMatrix, DVector};

use super::gray::Gray;
use super::{AlignModel, Transform};

/// What one pair's estimation gives.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PairFit {
    /// Template pixel → image pixel, at the pyramid's finest level.
    pub transform: Transform,
    /// The correlation coefficient reached (1 = identical up to gain/offset).
    pub score: f64,
    /// The correlation coefficient of the planes as they are (identity).
    pub identity_score: f64,
    /// Whether the last level's iterations settled (steps below 0.01 px).
    pub converged: bool,
}

/// Why a pair could not be aligned.
#[derive(Debug, Clone, PartialEq)]
pub struct PairFailure(pub String);

/// The pyramid of one plane: level 0 the finest, each next one halved,
/// down to about [`COARSEST`] px on the long side; every level smoothed.
pub struct Pyramid {
    pub levels: Vec<Level>,
}

/// One pyramid level: the smoothed plane and its gradients, interleaved.
pub struct Level {
    pub plane: Gray,
    /// (value, ∂x, ∂y) per pixel.
    samples: Vec<[f32; 3]>,
}

/// The coarsest level's long side is at most this (and above half of it).
pub const COARSEST: usize = 96;

impl Level {
    fn new(plane: Gray) -> Self {
        let smooth = plane.smoothed();
        let (gx, gy) = smooth.gradients();
        let samples = (0..smooth.data.len())
            .map(|i| [smooth.data[i], gx.data[i], gy.data[i]])
            .collect();
        Level {
            plane: smooth,
            samples,
        }
    }

    /// Bilinear (value, ∂x, ∂y) at (x, y); `None` outside.
    #[inline(always)]
    fn sample3(&self, x: f64, y: f64) -> Option<[f32; 3]> {
        let (w, h) = (self.plane.width, self.plane.height);
        if !(x >= 0.0 && y >= 0.0 && x <= (w - 1) as f64 && y <= (h - 1) as f64) {
            return None;
        }
        let (x0, y0) = (x.floor() as usize, y.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
        let (fx, fy) = ((x - x0 as f64) as f32, (y - y0 as f64) as f32);
        let s = &self.samples;
        let (a, b, c, d) = (
            s[y0 * w + x0],
            s[y0 * w + x1],
            s[y1 * w + x0],
            s[y1 * w + x1],
        );
        let mut out = [0.0; 3];
        for k in 0..3 {
            let top = a[k] + (b[k] - a[k]) * fx;
            let bottom = c[k] + (d[k] - c[k]) * fx;
            out[k] = top + (bottom - top) * fy;
        }
        Some(out)
    }
}

impl Pyramid {
    pub fn new(plane: Gray) -> Self {
        let mut planes = vec![plane];
        while let Some(last) = planes.last() {
            if last.width.max(last.height) <= COARSEST || last.width.min(last.height) < 16 {
                break;
            }
            let next = last.halved();
            planes.push(next);
        }
        Pyramid {
            levels: planes.into_iter().map(Level::new).collect(),
        }
    }
}

/// Running sums of template values t and image values i over the samples,
/// for their zero-mean norms and correlation.
#[derive(Default, Clone, Copy)]
struct Moments {
    n: f64,
    st: f64,
    si: f64,
    stt: f64,
    sii: f64,
    sti: f64,
}

impl Moments {
    #[inline(always)]
    fn add(&mut self, t: f64, i: f64) {
        self.n += 1.0;
        self.st += t;
        self.si += i;
        self.stt += t * t;
        self.sii += i * i;
        self.sti += t * i;
    }

    /// `‖t − t̄‖²`, `‖i − ī‖²` and `(t − t̄)·(i − ī)`.
    fn centred(&self) -> (f64, f64, f64) {
        let (mt, mi) = (self.st / self.n, self.si / self.n);
        (
            self.stt - self.n * mt * mt,
            self.sii - self.n * mi * mi,
            self.sti - self.n * mt * mi,
        )
    }

    /// The correlation coefficient; `None` without samples or contrast.
    fn correlation(&self) -> Option<f64> {
        let (tt, ii, ti) = self.centred();
        (self.n > 0.0 && tt * ii > 0.0).then(|| ti / (tt * ii).sqrt())
    }
}

/// Level `k + 1` → level `k` coordinates: `x_k = 2·x_{k+1} + 0.5`.
fn finer() -> Transform {
    Transform {
        m: [[2.0, 0.0, 0.5], [0.0, 2.0, 0.5]],
    }
}

/// The warp's Jacobian columns for `model` at centred coordinates (xc, yc):
/// for each parameter, (∂u/∂p, ∂v/∂p).
#[inline(always)]
fn jacobian(model: AlignModel, xc: f64, yc: f64, out: &mut [(f64, f64); 6]) -> usize {
    match model {
        AlignModel::Translation => {
            out[0] = (1.0, 0.0);
            out[1] = (0.0, 1.0);
            2
        }
        AlignModel::Similarity => {
            out[0] = (xc, yc);
            out[1] = (-yc, xc);
            out[2] = (1.0, 0.0);
            out[3] = (0.0, 1.0);
            4
        }
        AlignModel::Affine => {
            out[0] = (xc, 0.0);
            out[1] = (yc, 0.0);
            out[2] = (1.0, 0.0);
            out[3] = (0.0, xc);
            out[4] = (0.0, yc);
            out[5] = (0.0, 1.0);
            6
        }
    }
}

/// `m` moved by the parameter step `dp` (centred at `c`).
fn update(model: AlignModel, m: &Transform, dp: &[f64], c: (f64, f64)) -> Transform {
    // The step as a 2×3 change in centred coordinates…
    let mut d = [[0.0; 3]; 2];
    match model {
        AlignModel::Translation => {
            d[0][2] = dp[0];
            d[1][2] = dp[1];
        }
        AlignModel::Similarity => {
            d = [[dp[0], -dp[1], dp[2]], [dp[1], dp[0], dp[3]]];
        }
        AlignModel::Affine => {
            d = [[dp[0], dp[1], dp[2]], [dp[3], dp[4], dp[5]]];
        }
    }
    // … in absolute ones: d·(x − c) = d_lin·x + (d_t − d_lin·c).
    let mut out = *m;
    for (row, d) in out.m.iter_mut().zip(d) {
        row[0] += d[0];
        row[1] += d[1];
        row[2] += d[2] - d[0] * c.0 - d[1] * c.1;
    }
    out
}

/// Sampling stride for a level of `pixels` pixels: at most about 40k
/// samples (ECC's estimate is an average over them; more buy little).
fn stride(pixels: usize) -> usize {
    let mut s = 1;
    while pixels / (s * s) > 40_000 {
        s += 1;
    }
    s
}

/// The ECC iterations at one level: `t` the template level, `i` the image
/// level, from `m`. Returns the transform, the score and whether it settled.
fn ecc_level(
    t: &Level,
    i: &Level,
    model: AlignModel,
    m: Transform,
    iterations: usize,
    settle: f64,
) -> Result<(Transform, f64, bool), PairFailure> {
    // One loop per model, so that the parameter loops unroll.
    match model {
        AlignModel::Translation => ecc_level_n::<2>(t, i, model, m, iterations, settle),
        AlignModel::Similarity => ecc_level_n::<4>(t, i, model, m, iterations, settle),
        AlignModel::Affine => ecc_level_n::<6>(t, i, model, m, iterations, settle),
    }
}

fn ecc_level_n<const NP: usize>(
    t: &Level,
    i: &Level,
    model: AlignModel,
    mut m: Transform,
    iterations: usize,
    settle: f64,
) -> Result<(Transform, f64, bool), PairFailure> {
    let (w, h) = (t.plane.width, t.plane.height);
    let c = ((w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0);
    let s = stride(w * h);
    // Leave out the smoothing's clamped border.
    let margin = 2.min(w / 4).min(h / 4);
    let mut score = 0.0;
    let mut jac = [(0.0, 0.0); 6];
    for _ in 0..iterations {
        let np = NP;
        // Plain arrays in the loop (nalgebra's dynamic indexing is checked).
        let mut hm = [[0.0f64; NP]; NP];
        let mut ip = [0.0f64; NP];
        let mut tp = [0.0f64; NP];
        let mut sj = [0.0f64; NP];
        let mut mo = Moments::default();
        let mut g = [0.0f64; NP];
        for y in (margin..h - margin).step_by(s) {
            for x in (margin..w - margin).step_by(s) {
                let (u, v) = m.apply(x as f64, y as f64);
                let Some([iv, gx, gy]) = i.sample3(u, v) else {
                    continue;
                };
                let tv = t.plane.at(x, y) as f64;
                let iv = iv as f64;
                jacobian(model, x as f64 - c.0, y as f64 - c.1, &mut jac);
                for k in 0..NP {
                    g[k] = gx as f64 * jac[k].0 + gy as f64 * jac[k].1;
                }
                for a in 0..NP {
                    for b in a..NP {
                        hm[a][b] += g[a] * g[b];
                    }
                    ip[a] += g[a] * iv;
                    tp[a] += g[a] * tv;
                    sj[a] += g[a];
                }
                mo.add(tv, iv);
            }
        }
        let n = mo.n;
        let total = ((h - 2 * margin).div_ceil(s) * (w - 2 * margin).div_ceil(s)) as f64;
        if n < 64.0 || n < 0.25 * total {
            return Err(PairFailure(format!(
                "the planes overlap too little ({:.0} % of the samples)",
                100.0 * n / total.max(1.0)
            )));
        }
        let hm = DMatrix::<f64>::from_fn(np, np, |a, b| hm[a.min(b)][a.max(b)]);
        // Zero-mean image and template: Jᵀ(i − ī) = Jᵀi − ī·ΣJ.
        let (mt, mi) = (mo.st / n, mo.si / n);
        let ip = DVector::<f64>::from_fn(np, |a, _| ip[a] - sj[a] * mi);
        let tp = DVector::<f64>::from_fn(np, |a, _| tp[a] - sj[a] * mt);
        let (t_norm2, i_norm2, corr) = mo.centred();
        if !(i_norm2 > 1e-9 * n && t_norm2 > 1e-9 * n) {
            return Err(PairFailure("a plane has no contrast to align on".into()));
        }
        score = corr / (i_norm2 * t_norm2).sqrt();
        let Some(hinv) = hm.try_inverse() else {
            return Err(PairFailure(
                "no texture to align on (singular system)".into(),
            ));
        };
        let hip = &hinv * &ip;
        let lambda_n = i_norm2 - ip.dot(&hip);
        let lambda_d = corr - tp.dot(&hip);
        if lambda_d.is_nan() || lambda_d <= 0.0 {
            return Err(PairFailure(
                "the correlation would decrease: the planes look unrelated".into(),
            ));
        }
        let lambda = lambda_n / lambda_d;
        let dp = &hinv * (&tp * lambda - &ip);
        if dp.iter().any(|v| !v.is_finite()) {
            return Err(PairFailure("the estimate diverged".into()));
        }
        let next = update(model, &m, dp.as_slice(), c);
        let moved = next.max_corner_distance(&m, w as f64, h as f64);
        m = next;
        if moved < settle {
            return Ok((m, score, true));
        }
    }
    Ok((m, score, false))
}

/// The integer shift of `i` against `t` (coarsest level) with the highest
/// zero-mean normalised correlation, over ±`radius` px.
fn seed_shift(t: &Gray, i: &Gray, radius: isize) -> (f64, f64) {
    let (w, h) = (t.width as isize, t.height as isize);
    let mut best: (f64, isize, isize) = (f64::MIN, 0, 0);
    for dy in -radius..=radius {
        for dx in -radius..=radius {
            let (x0, x1) = (0.max(-dx), w.min(i.width as isize - dx));
            let (y0, y1) = (0.max(-dy), h.min(i.height as isize - dy));
            if x1 - x0 < w / 2 || y1 - y0 < h / 2 {
                continue;
            }
            let mut mo = Moments::default();
            for y in y0..y1 {
                for x in x0..x1 {
                    let tv = t.at(x as usize, y as usize) as f64;
                    let iv = i.at((x + dx) as usize, (y + dy) as usize) as f64;
                    mo.add(tv, iv);
                }
            }
            let score = mo.correlation().unwrap_or(f64::MIN);
            // Ties go to the smaller shift.
            let tie = (dx.abs() + dy.abs()) < best.1.abs() + best.2.abs();
            if score > best.0 + 1e-12 || ((score - best.0).abs() <= 1e-12 && tie) {
                best = (score, dx, dy);
            }
        }
    }
    (best.1 as f64, best.2 as f64)
}

/// Aligns `image` to `template`: the transform maps template pixels (at
/// level 0) to image pixels.
pub fn align_pair(
    template: &Pyramid,
    image: &Pyramid,
    model: AlignModel,
) -> Result<PairFit, PairFailure> {
    let top = template.levels.len().min(image.levels.len()) - 1;
    let (t, i) = (&template.levels[top].plane, &image.levels[top].plane);
    // The seed on one more halving (at most 48 px), over ±10 % of it: 100 px
    // at the 1024 px of the reduced plane.
    let (t2, i2) = (t.halved(), i.halved());
    let radius = (t2.width.max(t2.height) / 10).clamp(2, 6) as isize;
    let (dx, dy) = seed_shift(&t2, &i2, radius);
    let mut m = finer()
        .compose(&Transform::translation(dx, dy))
        .compose(&finer().inverse());
    let mut fit = None;
    for level in (0..=top).rev() {
        // Coarse levels find the basin; fine ones refine what they found.
        let iterations = match level {
            _ if level == top => 30,
            0 => 4,
            _ => 6,
        };
        let (next, score, converged) = ecc_level(
            &template.levels[level],
            &image.levels[level],
            model,
            m,
            iterations,
            0.02,
        )?;
        fit = Some(PairFit {
            transform: next,
            score,
            identity_score: 0.0,
            converged,
        });
        if level > 0 {
            m = finer().compose(&next).compose(&finer().inverse());
        } else {
            m = next;
        }
    }
    let fit = fit.expect("a pyramid has at least one level");
    let base = &template.levels[0].plane;
    plausible(&m, base.width as f64, base.height as f64)?;
    let identity_score =
        correlation(&template.levels[0], &image.levels[0], &Transform::IDENTITY).unwrap_or(0.0);
    Ok(PairFit {
        transform: m,
        identity_score,
        ..fit
    })
}

/// The correlation coefficient of `t` and `i` seen through `m` (level
/// pixels), over the same samples as [`ecc_level`]; `None` without overlap
/// or contrast.
fn correlation(t: &Level, i: &Level, m: &Transform) -> Option<f64> {
    let (w, h) = (t.plane.width, t.plane.height);
    let s = stride(w * h);
    let margin = 2.min(w / 4).min(h / 4);
    let mut mo = Moments::default();
    for y in (margin..h - margin).step_by(s) {
        for x in (margin..w - margin).step_by(s) {
            let (u, v) = m.apply(x as f64, y as f64);
            if let Some([iv, _, _]) = i.sample3(u, v) {
                mo.add(t.plane.at(x, y) as f64, iv as f64);
            }
        }
    }
    mo.correlation()
}

/// Whether moving by a transform explains the pair better than leaving it
/// as it is: the decorrelation `1 − ρ` must fall by a factor of
/// [`SIGNIFICANCE`]. A blurring object grows from plane to plane, which a
/// scale explains a little (inclined glass fingers of a still simulated
/// stack: factors 1.03–2.2, most fits not converged); a real motion of a
/// textured scene decorrelates it many times more than what is left after
/// alignment (the pcb stack's breathing: 2.6–11, all converged).
pub fn significant(identity_score: f64, score: f64, factor: f64) -> bool {
    (1.0 - identity_score) > factor * (1.0 - score).max(1e-6)
}

/// [`significant`]'s factor for the estimation's pairs.
pub const SIGNIFICANCE: f64 = 2.5;
/// [`significant`]'s factor for the quick look, which only decides whether
/// the estimation runs: lenient, so that no moving stack is missed.
pub const QUICK_SIGNIFICANCE: f64 = 1.5;

/// Neighbour planes of a focal stack differ by a few percent of scale, a
/// degree of rotation and some tens of pixels at most; a fit far beyond
/// (10 % scale, 5°, a quarter of the frame) matched something else (frames
/// that are not a focal stack, or a plane with nothing to align on).
fn plausible(m: &Transform, w: f64, h: f64) -> Result<(), PairFailure> {
    let (scale, rotation, (tx, ty)) = m.decompose(w, h);
    if (scale - 1.0).abs() > 0.1 || rotation.abs() > 5.0 || tx.hypot(ty) > 0.25 * w.max(h) {
        return Err(PairFailure(format!(
            "implausible between neighbour planes: scale {scale:.3}, rotation {rotation:.2}°, shift {:.1} px",
            tx.hypot(ty)
        )));
    }
    Ok(())
}

/// A quick look at one level only, from the identity, a few iterations: the
/// pair's transform at that level, or why it failed. `auto` uses it to tell
/// a stack that does not move from one that does.
pub fn quick_pair(
    template: &Gray,
    image: &Gray,
    model: AlignModel,
) -> Result<PairFit, PairFailure> {
    let (t, i) = (Level::new(template.clone()), Level::new(image.clone()));
    let identity_score = correlation(&t, &i, &Transform::IDENTITY).unwrap_or(0.0);
    let (transform, score, converged) = ecc_level(&t, &i, model, Transform::IDENTITY, 6, 0.005)?;
    plausible(&transform, template.width as f64, template.height as f64)?;
    Ok(PairFit {
        transform,
        score,
        identity_score,
        converged,
    })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::align::warp;
    use crate::frame::Frame;

    /// A smooth random texture (sums of blobs), 8-bit.
    pub(crate) fn texture(w: u32, h: u32, seed: u64) -> Frame {
        let mut rng = crate::sim::rng::Rng::new(seed);
        let blobs: Vec<(f64, f64, f64, f64)> = (0..400)
            .map(|_| {
                (
                    rng.f64() * w as f64,
                    rng.f64() * h as f64,
                    2.0 + 6.0 * rng.f64(),
                    rng.f64() * 2.0 - 1.0,
                )
            })
            .collect();
        let data = (0..h)
            .flat_map(|y| (0..w).map(move |x| (x, y)))
            .map(|(x, y)| {
                let mut v = 128.0;
                for &(bx, by, r, a) in &blobs {
                    let d2 = ((x as f64 - bx).powi(2) + (y as f64 - by).powi(2)) / (r * r);
                    if d2 < 9.0 {
                        v += 60.0 * a * (-d2).exp();
                    }
                }
                v.clamp(0.0, 255.0) as u8
            })
            .collect();
        Frame::gray8(w, h, data).unwrap()
    }

    fn pyramid(f: &Frame) -> Pyramid {
        Pyramid::new(Gray::reduced(f, 1))
    }

    #[test]
    fn recovers_a_known_similarity() {
        let t = texture(320, 240, 5);
        for (model, m) in [
            (
                AlignModel::Similarity,
                Transform::similarity(1.02, 0.6_f64.to_radians(), 7.3, -4.6),
            ),
            (AlignModel::Translation, Transform::translation(-11.4, 3.25)),
            (
                AlignModel::Affine,
                Transform {
                    m: [[1.01, 0.004, 2.0], [-0.003, 0.995, -1.5]],
                },
            ),
        ] {
            // The image is the template seen through m: image(m·x) = template(x).
            let image = warp::warp(&t, &m.inverse(), 320, 240).unwrap();
            let fit = align_pair(&pyramid(&t), &pyramid(&image), model).unwrap();
            let err = fit.transform.max_corner_distance(&m, 320.0, 240.0);
            assert!(
                err < 0.15,
                "{model:?}: corner error {err} px, got {:?}",
                fit.transform
            );
            assert!(fit.score > 0.95, "{}", fit.score);
        }
    }

    #[test]
    fn blank_planes_fail() {
        let blank = Frame::gray8(64, 64, vec![100; 64 * 64]).unwrap();
        let t = texture(64, 64, 1);
        assert!(align_pair(&pyramid(&t), &pyramid(&blank), AlignModel::Similarity).is_err());
    }
}
