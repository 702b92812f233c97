//! The synthetic scene of `allfocus bench` ([`DemoScene`]): a textured
//! surface, tilted and with a dome on it, seen through an objective whose
//! blur grows with the distance of each point from the focal plane, plus
//! seeded camera noise. Much cheaper to render than the simulator's scenes
//! ([`super::render`]), and without their ground truth: frames for timing
//! the stacker, not for measuring its accuracy. Rendering is parallel on the
//! rayon pool and deterministic for a seed.
//!
//! The blur is rendered cheaply: the texture is blurred once at a ladder of
//! Gaussian widths, and each pixel of each plane blends the two rungs around
//! its own blur width. Blur grows monotonically with |z − z_k|, which is all
//! a focus measure needs to find the surface.

use crate::error::Result;
use crate::frame::{Frame, PixelFormat};
use rayon::prelude::*;

/// Rungs of the blur ladder.
const LEVELS: usize = 20;
/// The widest blur (Gaussian σ, px); points farther out of focus stay at it.
const MAX_SIGMA: f32 = 6.0;
/// Camera noise, σ as a fraction of full scale (1 DN at 8 bits).
const NOISE: f32 = 1.0 / 255.0;
/// Dark and bright colour of the RGB rendering (a circuit-board look).
const DARK: [f32; 3] = [28.0, 52.0, 30.0];
const BRIGHT: [f32; 3] = [236.0, 196.0, 112.0];

/// A rendered focal sweep: N planes over SWING µm, plane k at z = k·SWING/N.
pub struct DemoScene {
    pub width: u32,
    pub height: u32,
    pub planes: usize,
    pub swing_um: f32,
    seed: u64,
    /// The surface height above plane 0, µm, row-major.
    truth_um: Vec<f32>,
    /// The texture blurred at `level_sigma(l)`.
    levels: Vec<Vec<f32>>,
    /// Blur σ (px) per µm of defocus.
    blur_per_um: f32,
}

fn level_sigma(l: usize) -> f32 {
    // Quadratic spacing: fine steps near focus, where the focus measure looks.
    MAX_SIGMA * (l as f32 / (LEVELS - 1) as f32).powi(2)
}

impl DemoScene {
    /// A W×H scene swept over `planes` planes and `swing_um` µm.
    pub fn new(width: u32, height: u32, planes: usize, swing_um: f32, seed: u64) -> Self {
        let (w, h) = (width as usize, height as usize);
        let texture = texture(w, h, seed);
        let levels = (0..LEVELS)
            .into_par_iter()
            .map(|l| gaussian_blur(&texture, w, h, level_sigma(l)))
            .collect();
        DemoScene {
            width,
            height,
            planes,
            swing_um,
            seed,
            truth_um: surface(w, h, swing_um),
            levels,
            // The widest blur is reached 30% of the swing away from focus.
            blur_per_um: MAX_SIGMA / (0.3 * swing_um),
        }
    }

    /// The frame taken at focal plane `k`.
    pub fn render(&self, k: usize, format: PixelFormat) -> Result<Frame> {
        let z = k as f32 * self.swing_um / self.planes as f32;
        let n = self.truth_um.len();
        let value = |i: usize| {
            let sigma = (self.blur_per_um * (self.truth_um[i] - z).abs()).min(MAX_SIGMA);
            let u = (sigma / MAX_SIGMA).sqrt() * (LEVELS - 1) as f32;
            let l = (u as usize).min(LEVELS - 2);
            let f = u - l as f32;
            let v = (1.0 - f) * self.levels[l][i] + f * self.levels[l + 1][i];
            let noise = gauss(self.seed ^ 0x9e37_79b9, (k * n + i) as u64) * NOISE;
            (0.08 + 0.84 * v, noise)
        };
        let (w, h) = (self.width, self.height);
        match format {
            PixelFormat::Gray8 => Frame::gray8(
                w,
                h,
                (0..n)
                    .into_par_iter()
                    .map(|i| {
                        let (v, e) = value(i);
                        ((v + e).clamp(0.0, 1.0) * 255.0).round() as u8
                    })
                    .collect(),
            ),
            PixelFormat::Gray16 => Frame::gray16(
                w,
                h,
                (0..n)
                    .into_par_iter()
                    .map(|i| {
                        let (v, e) = value(i);
                        ((v + e).clamp(0.0, 1.0) * 65535.0).round() as u16
                    })
                    .collect(),
            ),
            PixelFormat::Rgb8 => Frame::rgb8(
                w,
                h,
                (0..n)
                    .into_par_iter()
                    .flat_map_iter(|i| {
                        // Colour is linear in the (blurred) intensity, so it
                        // blurs exactly as the grey rendering does.
                        let (v, e) = value(i);
                        (0..3).map(move |c| {
                            let x = DARK[c] + v * (BRIGHT[c] - DARK[c]) + 255.0 * e;
                            x.clamp(0.0, 255.0).round() as u8
                        })
                    })
                    .collect(),
            ),
        }
    }
}

/// The surface: a plane tilted along x and y, with a spherical dome.
fn surface(w: usize, h: usize, swing: f32) -> Vec<f32> {
    let (cx, cy) = (0.66 * w as f32, 0.42 * h as f32);
    let radius = 0.22 * w.min(h) as f32;
    (0..w * h)
        .map(|i| {
            let (x, y) = ((i % w) as f32, (i / w) as f32);
            let tilt = 0.12 + 0.5 * x / w as f32 + 0.12 * y / h as f32;
            let r2 = ((x - cx).powi(2) + (y - cy).powi(2)) / (radius * radius);
            let dome = 0.22 * (1.0 - r2).max(0.0).sqrt();
            swing * (tilt + dome)
        })
        .collect()
}

/// A texture in [0, 1]: value noise over several scales, with one nearly
/// flat patch (texture-less: low confidence there).
fn texture(w: usize, h: usize, seed: u64) -> Vec<f32> {
    const OCTAVES: [(f32, f32); 5] = [
        (2.0, 0.35),
        (4.0, 0.25),
        (8.0, 0.2),
        (16.0, 0.12),
        (32.0, 0.08),
    ];
    let (px, py) = (0.22 * w as f32, 0.72 * h as f32);
    let patch = 0.13 * w.min(h) as f32;
    (0..w * h)
        .into_par_iter()
        .map(|i| {
            let (x, y) = ((i % w) as f32, (i / w) as f32);
            let mut t = 0.0;
            for (o, &(cell, weight)) in OCTAVES.iter().enumerate() {
                t += weight * value_noise(x / cell, y / cell, seed.wrapping_add(o as u64));
            }
            let d = ((x - px).powi(2) + (y - py).powi(2)).sqrt() / patch;
            let contrast = 0.04 + 0.96 * smoothstep(0.8, 1.2, d);
            (0.5 + 1.8 * contrast * (t - 0.5)).clamp(0.0, 1.0)
        })
        .collect()
}

fn smoothstep(a: f32, b: f32, x: f32) -> f32 {
    let t = ((x - a) / (b - a)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// SplitMix64's finaliser: a well-mixed 64-bit hash.
fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Uniform in [0, 1) from a seed and a counter.
fn uniform(seed: u64, n: u64) -> f32 {
    (mix(seed ^ mix(n)) >> 40) as f32 / (1u64 << 24) as f32
}

/// Roughly standard normal (Irwin–Hall: four uniforms, centred and scaled).
fn gauss(seed: u64, n: u64) -> f32 {
    let s: f32 = (0..4).map(|j| uniform(seed.wrapping_add(j), n)).sum();
    (s - 2.0) * 3f32.sqrt()
}

/// Smoothly interpolated random values on the integer lattice.
fn value_noise(x: f32, y: f32, seed: u64) -> f32 {
    let (ix, iy) = (x.floor(), y.floor());
    let (fx, fy) = (x - ix, y - iy);
    let (sx, sy) = (fx * fx * (3.0 - 2.0 * fx), fy * fy * (3.0 - 2.0 * fy));
    let at = |dx: i64, dy: i64| {
        let key =
            ((ix as i64 + dx) as u64).wrapping_mul(0x1f1f_1f1f) ^ (((iy as i64 + dy) as u64) << 32);
        uniform(seed, key)
    };
    let top = at(0, 0) + sx * (at(1, 0) - at(0, 0));
    let bottom = at(0, 1) + sx * (at(1, 1) - at(0, 1));
    top + sy * (bottom - top)
}

/// Separable Gaussian blur, edges clamped; σ = 0 copies.
fn gaussian_blur(src: &[f32], w: usize, h: usize, sigma: f32) -> Vec<f32> {
    if sigma <= 0.0 || w == 0 || h == 0 {
        return src.to_vec();
    }
    let r = (3.0 * sigma).ceil() as i64;
    let mut kernel: Vec<f32> = (-r..=r)
        .map(|i| (-(i * i) as f32 / (2.0 * sigma * sigma)).exp())
        .collect();
    let total: f32 = kernel.iter().sum();
    kernel.iter_mut().for_each(|k| *k /= total);
    let clamp = |v: i64, n: usize| v.clamp(0, n as i64 - 1) as usize;
    let mut tmp = vec![0.0; w * h];
    tmp.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        for (x, out) in row.iter_mut().enumerate() {
            *out = (-r..=r)
                .zip(&kernel)
                .map(|(i, k)| k * src[y * w + clamp(x as i64 + i, w)])
                .sum();
        }
    });
    let mut out = vec![0.0; w * h];
    out.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        for (x, o) in row.iter_mut().enumerate() {
            *o = (-r..=r)
                .zip(&kernel)
                .map(|(j, k)| k * tmp[clamp(y as i64 + j, h) * w + x])
                .sum();
        }
    });
    out
}
