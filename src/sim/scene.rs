//! The 3D scene under the microscope, in µm (docs/design.md, "Scene geometry and
//! coordinates"): x right and y down from the image's top-left corner, pixel
//! centres at (i + 0.5)·um_per_px, z along the optical axis in µm above focal
//! plane 0.
//!
//! Every object is a thin amplitude mask: a transmission `T(x, y)` (1 = clear,
//! below 1 absorbs or refracts light out of the objective's aperture, above 1
//! concentrates it, as a glass body acting as a lens does) at a depth
//! `z(x, y)`. Rasterised, an object is a [`Layer`]: the modulation `T − 1`,
//! the depth and the coverage of each pixel of its bounding rectangle, anti-
//! aliased by 4×4 supersampling.
//!
//! - Specimen surface: a multi-scale texture (fractal value noise plus small
//!   dark particles) painted on a smooth height field (tilt, curvature, gentle
//!   bumps), kept inside the sweep.
//! - Glass micro-fingers (paper B §3.1): pulled-glass cones with a rounded
//!   point. Transparent: across the finger the borders are darker than the
//!   background and a middle band, where the curved glass acts as a lens, is
//!   the brightest (paper B §3.1.1), so an AIF shows three regions and four
//!   edge lines L1..L4 with the line types 0 1 0 1 of Table 1. The depth of a
//!   glass pixel is the z of the axis there: the glass is inclined to the
//!   object plane by `inclination_deg` (§3.1.4) and rises away from its tip.
//! - Micropipette: a slower-tapering tube with a fire-polished round end
//!   (§3.1.4): dark walls, clear lumen.
//! - Microspheres (§3.2): transparent balls resting on the glass plate, dark
//!   rim, bright centre; the whole disc is drawn at the centre's z, the plane
//!   of its outermost contour (the assumption of Contour-Depth Averaging).
//! - Plate (the occlusion scene): a flat textured plane like the specimen's
//!   but mostly opaque (transmission 0.15–0.5), cut to a half-plane and a
//!   disc; where it covers a pixel the truth depth is the plate's.
//! - Background: a smooth illumination field (vignetting, flat-field drift)
//!   with no depth.
//!
//! Layouts: `Microhand` is paper B's (two fingers roughly vertical with the
//! tips UP, inclined toward each other, a microsphere beside them); `Needles`
//! is paper A's §III.D (two needles entering from the right, tips at their
//! LEFT ends, the upper one both higher in the image and 100–200 µm higher in
//! z than the lower one); `Occlusion` is a flat specimen at 20 % of the
//! sweep under the plate at 75 %, covering `x < 0.45·W` and a disc right of
//! it.

use super::optics::Rect;
use super::rng::{hash, unit_f32, Rng};
use super::{Scene, SimConfig};

/// Supersampling per axis.
const SS: usize = 4;

/// One rasterised object.
#[derive(Debug, Clone, Default)]
pub struct Layer {
    pub rect: Rect,
    /// `T − 1` per pixel of `rect` (0 where the object is absent or clear).
    pub m: Vec<f32>,
    /// Depth in µm per pixel of `rect`.
    pub z: Vec<f32>,
    /// Fraction of the pixel the object covers.
    pub cover: Vec<f32>,
}

impl Layer {
    fn new(rect: Rect) -> Self {
        let n = rect.w * rect.h;
        Layer {
            rect,
            m: vec![0.0; n],
            z: vec![0.0; n],
            cover: vec![0.0; n],
        }
    }
}

/// The image grid the scene is rasterised on.
#[derive(Debug, Clone, Copy)]
pub struct Grid {
    pub width: usize,
    pub height: usize,
    pub um_per_px: f64,
}

impl Grid {
    fn full(&self) -> Rect {
        Rect {
            x0: 0,
            y0: 0,
            w: self.width,
            h: self.height,
        }
    }

    /// The pixels whose centres fall in [x0, x1]×[y0, y1] µm, grown by one.
    fn rect_um(&self, x0: f64, y0: f64, x1: f64, y1: f64) -> Rect {
        let to_px =
            |v: f64, n: usize| ((v / self.um_per_px).floor() as i64).clamp(0, n as i64) as usize;
        let (a, b) = (
            to_px(x0, self.width).saturating_sub(1),
            (to_px(x1, self.width) + 2).min(self.width),
        );
        let (c, d) = (
            to_px(y0, self.height).saturating_sub(1),
            (to_px(y1, self.height) + 2).min(self.height),
        );
        Rect {
            x0: a,
            y0: c,
            w: b.saturating_sub(a),
            h: d.saturating_sub(c),
        }
    }
}

/// Smooth fade of value noise (quintic, C2).
#[inline]
fn fade(t: f32) -> f32 {
    t * t * t * (t * (t * 6.0 - 15.0) + 10.0)
}

/// Value noise in about [−1, 1] at (x, y) lattice units: hashed lattice
/// values, interpolated.
fn value_noise(seed: u64, x: f64, y: f64) -> f32 {
    let (fx, fy) = (x.floor(), y.floor());
    let (ix, iy) = (fx as i64, fy as i64);
    let (tx, ty) = (fade((x - fx) as f32), fade((y - fy) as f32));
    let l = |i: i64, j: i64| unit_f32(hash(seed, &[i as u64, j as u64])) * 2.0 - 1.0;
    let top = l(ix, iy) + (l(ix + 1, iy) - l(ix, iy)) * tx;
    let bot = l(ix, iy + 1) + (l(ix + 1, iy + 1) - l(ix, iy + 1)) * tx;
    top + (bot - top) * ty
}

/// Fractal value noise over octaves of wavelength `λ0·2^k` µm, amplitude
/// equal per octave (the 1/f spectrum of natural images), scaled to about unit standard deviation.
fn fbm(seed: u64, x: f64, y: f64, lambda0: f64, octaves: u32) -> f32 {
    let (mut s, mut norm) = (0.0f32, 0.0f32);
    for k in 0..octaves {
        let lambda = lambda0 * (1u64 << k) as f64;
        let amp = 1.0f32;
        s += amp * value_noise(seed.wrapping_add(k as u64 * 0x9E37), x / lambda, y / lambda);
        norm += amp * amp;
    }
    // Interpolated value noise has a standard deviation of about 0.35.
    s / (norm.sqrt() * 0.35)
}

/// The specimen: texture on a height field.
#[derive(Debug, Clone)]
pub struct Surface {
    seed: u64,
    contrast: f32,
    /// Transmission of the clearest texture (1 for a specimen; below 1 for
    /// a mostly opaque plate).
    gain: f32,
    tilt: [f64; 2],
    curvature: f64,
    bumps: f64,
    /// Centre and half-size (µm) the shape is expressed in.
    centre: [f64; 2],
    half: f64,
    /// Affine map of the raw shape onto the chosen z range.
    z_scale: f64,
    z_offset: f64,
    particles: Vec<([f64; 2], f64, f32)>,
    pub z_min_um: f64,
    pub z_max_um: f64,
}

impl Surface {
    fn random(rng: &mut Rng, grid: &Grid, z_lo: f64, z_hi: f64) -> Self {
        let (wu, hu) = (
            grid.width as f64 * grid.um_per_px,
            grid.height as f64 * grid.um_per_px,
        );
        let mut s = Surface {
            seed: rng.next_u64(),
            contrast: 0.6,
            gain: 1.0,
            tilt: [rng.range(-1.0, 1.0), rng.range(-1.0, 1.0)],
            curvature: rng.range(-1.0, 1.0),
            bumps: rng.range(0.1, 0.5),
            centre: [wu / 2.0, hu / 2.0],
            half: wu.min(hu) / 2.0,
            z_scale: 1.0,
            z_offset: 0.0,
            particles: Vec::new(),
            z_min_um: 0.0,
            z_max_um: 0.0,
        };
        s.particles = particles(rng, wu, hu);
        // Map the raw shape's range over the pixel grid onto the chosen one.
        let span = (z_hi - z_lo).max(0.0);
        let range = span * rng.range(0.5, 0.9);
        let lo = z_lo + rng.range(0.0, span - range);
        let (mut mn, mut mx) = (f64::INFINITY, f64::NEG_INFINITY);
        for j in 0..grid.height {
            for i in 0..grid.width {
                let v = s.raw(
                    (i as f64 + 0.5) * grid.um_per_px,
                    (j as f64 + 0.5) * grid.um_per_px,
                );
                mn = mn.min(v);
                mx = mx.max(v);
            }
        }
        s.z_scale = if mx > mn { range / (mx - mn) } else { 0.0 };
        s.z_offset = lo - mn * s.z_scale;
        s.z_min_um = lo;
        s.z_max_um = lo + if mx > mn { range } else { 0.0 };
        s
    }

    /// A flat textured plane at `z_um`: the same texture and particles as
    /// [`Surface::random`]'s, its clearest transmission `gain` and its
    /// texture's depth of modulation `contrast` (`T = gain·(1 − contrast·u)`,
    /// u ∈ [0, 1] the texture).
    fn flat(rng: &mut Rng, grid: &Grid, z_um: f64, gain: f32, contrast: f32) -> Self {
        let (wu, hu) = (
            grid.width as f64 * grid.um_per_px,
            grid.height as f64 * grid.um_per_px,
        );
        Surface {
            seed: rng.next_u64(),
            contrast,
            gain,
            tilt: [0.0; 2],
            curvature: 0.0,
            bumps: 0.0,
            centre: [wu / 2.0, hu / 2.0],
            half: wu.min(hu) / 2.0,
            z_scale: 0.0,
            z_offset: z_um,
            particles: particles(rng, wu, hu),
            z_min_um: z_um,
            z_max_um: z_um,
        }
    }

    fn raw(&self, x: f64, y: f64) -> f64 {
        let (u, v) = (
            (x - self.centre[0]) / self.half,
            (y - self.centre[1]) / self.half,
        );
        self.tilt[0] * u
            + self.tilt[1] * v
            + self.curvature * (u * u + v * v)
            + self.bumps * value_noise(self.seed ^ 0xB0, x / 90.0, y / 90.0) as f64
    }

    /// Surface height in µm at (x, y) µm.
    pub fn height_um(&self, x: f64, y: f64) -> f64 {
        self.raw(x, y) * self.z_scale + self.z_offset
    }

    fn transmission(&self, x: f64, y: f64) -> f32 {
        // Linear in the noise, clipped only beyond 2.5σ: a squashed or
        // often clipped texture would leave flat, focus-less patches.
        let t = fbm(self.seed, x, y, 1.6, 6);
        let u = (0.5 + 0.2 * t).clamp(0.0, 1.0);
        self.gain * (1.0 - self.contrast * u)
    }

    fn rasterise(&self, grid: &Grid) -> Layer {
        let mut layer = Layer::new(grid.full());
        let upp = grid.um_per_px;
        let w = grid.width;
        for j in 0..grid.height {
            for i in 0..w {
                let (x, y) = ((i as f64 + 0.5) * upp, (j as f64 + 0.5) * upp);
                let k = j * w + i;
                layer.m[k] = self.transmission(x, y) - 1.0;
                layer.z[k] = self.height_um(x, y) as f32;
                layer.cover[k] = 1.0;
            }
        }
        for &(c, r, dark) in &self.particles {
            let rect = grid.rect_um(c[0] - r, c[1] - r, c[0] + r, c[1] + r);
            for j in rect.y0..rect.y0 + rect.h {
                for i in rect.x0..rect.x0 + rect.w {
                    let cov = disc_coverage(grid, i, j, c, r);
                    if cov > 0.0 {
                        let k = j * w + i;
                        let t = (1.0 + layer.m[k]) * (1.0 - dark * cov);
                        layer.m[k] = t - 1.0;
                    }
                }
            }
        }
        layer
    }
}

/// Small dark particles (debris, organelles) scattered over a `wu`×`hu` µm
/// field, one per 40×40 µm: centre, radius (µm) and darkness. Sharp edges at
/// all scales.
fn particles(rng: &mut Rng, wu: f64, hu: f64) -> Vec<([f64; 2], f64, f32)> {
    let count = ((wu * hu) / (40.0 * 40.0)).round() as usize;
    (0..count)
        .map(|_| {
            let c = [rng.range(0.0, wu), rng.range(0.0, hu)];
            (c, rng.range(1.0, 6.0), rng.range(0.2, 0.5) as f32)
        })
        .collect()
}

/// A near, mostly opaque plate over part of the field (the occlusion scene):
/// a flat textured [`Surface`] cut to the union of the half-plane
/// `x < edge_x_um` (a straight edge) and a disc (a curved one).
#[derive(Debug, Clone)]
pub struct Plate {
    pub texture: Surface,
    pub edge_x_um: f64,
    pub disc_centre_um: [f64; 2],
    pub disc_radius_um: f64,
}

impl Plate {
    /// z of the plate, µm.
    pub fn z_um(&self) -> f64 {
        self.texture.z_min_um
    }

    /// Whether (x, y) µm lies on the plate.
    fn covers(&self, x: f64, y: f64) -> bool {
        let (dx, dy) = (x - self.disc_centre_um[0], y - self.disc_centre_um[1]);
        x < self.edge_x_um || dx * dx + dy * dy <= self.disc_radius_um * self.disc_radius_um
    }

    /// The texture's layer, its modulation and coverage weighted by the
    /// fraction of each pixel on the plate (4×4 supersampling).
    fn rasterise(&self, grid: &Grid) -> Layer {
        let mut layer = self.texture.rasterise(grid);
        let upp = grid.um_per_px;
        for j in 0..grid.height {
            for i in 0..grid.width {
                let mut n = 0;
                for sy in 0..SS {
                    for sx in 0..SS {
                        let x = (i as f64 + (sx as f64 + 0.5) / SS as f64) * upp;
                        let y = (j as f64 + (sy as f64 + 0.5) / SS as f64) * upp;
                        n += self.covers(x, y) as usize;
                    }
                }
                let cov = n as f32 / (SS * SS) as f32;
                let k = j * grid.width + i;
                layer.m[k] *= cov;
                layer.cover[k] = cov;
            }
        }
        layer
    }
}

/// Fraction of pixel (i, j) inside the disc (centre c, radius r µm).
fn disc_coverage(grid: &Grid, i: usize, j: usize, c: [f64; 2], r: f64) -> f32 {
    let upp = grid.um_per_px;
    let mut n = 0;
    for sy in 0..SS {
        for sx in 0..SS {
            let x = (i as f64 + (sx as f64 + 0.5) / SS as f64) * upp - c[0];
            let y = (j as f64 + (sy as f64 + 0.5) / SS as f64) * upp - c[1];
            if x * x + y * y <= r * r {
                n += 1;
            }
        }
    }
    n as f32 / (SS * SS) as f32
}

/// What a glass element is, which sets its cross-section.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GlassKind {
    /// A pulled-glass micro-finger or needle: a solid cone, sharp point.
    Finger,
    /// A micropipette: a tube with a round, fire-polished end.
    Pipette,
}

/// A pulled-glass element: finger, needle or pipette.
#[derive(Debug, Clone)]
pub struct Glass {
    pub name: String,
    pub kind: GlassKind,
    /// The end point of the glass's silhouette (x, y) and the axis's z there, µm.
    pub tip_um: [f64; 3],
    /// In-image angle of the axis from the tip toward the base, degrees from
    /// +x toward +y (90 = straight down the image).
    pub direction_deg: f64,
    /// Angle of the axis to the object plane (paper B §3.1.4); z rises away
    /// from the tip.
    pub inclination_deg: f64,
    pub tip_radius_um: f64,
    /// Radius growth per µm of axis length (tangent of the half cone angle).
    pub taper: f64,
    pub max_radius_um: f64,
    pub velocity_um_s: [f64; 3],
}

impl Glass {
    /// Transmission across the glass at `v = |u|/r` ∈ [0, 1].
    fn profile(&self, v: f64) -> f32 {
        match self.kind {
            // Dark borders, bright lens-like middle band (paper B §3.1.1).
            GlassKind::Finger => {
                if v < 0.38 {
                    1.12
                } else {
                    0.42
                }
            }
            // Dark walls, nearly clear lumen.
            GlassKind::Pipette => {
                if v < 0.7 {
                    1.04
                } else {
                    0.40
                }
            }
        }
    }

    /// `(v, s)` of a point (µm) relative to the glass at `tip` (xy): the
    /// normalised distance from the axis (inside when ≤ 1) and the distance
    /// along the projected axis from the tip.
    fn locate(&self, tip: [f64; 2], dir: [f64; 2], x: f64, y: f64) -> (f64, f64) {
        let (dx, dy) = (x - tip[0], y - tip[1]);
        let s = dx * dir[0] + dy * dir[1];
        let u = -dx * dir[1] + dy * dir[0];
        let rt = self.tip_radius_um;
        if s < rt {
            // The round end: a circle of the tip radius whose far edge is the tip.
            let (cx, cy) = (dx - rt * dir[0], dy - rt * dir[1]);
            ((cx * cx + cy * cy).sqrt() / rt, s)
        } else {
            let l = (s - rt) / self.inclination_deg.to_radians().cos();
            let r = (rt + self.taper * l).min(self.max_radius_um);
            (u.abs() / r, s)
        }
    }

    fn rasterise(&self, grid: &Grid, offset: [f64; 3]) -> Layer {
        let tip = [self.tip_um[0] + offset[0], self.tip_um[1] + offset[1]];
        let z_tip = self.tip_um[2] + offset[2];
        let th = self.direction_deg.to_radians();
        let dir = [th.cos(), th.sin()];
        let slope = self.inclination_deg.to_radians().tan();
        let upp = grid.um_per_px;
        // Long enough to leave the image from anywhere on it.
        let reach = (grid.width + grid.height) as f64 * upp * 1.5;
        let rmax = self.max_radius_um + upp;
        let end = [tip[0] + reach * dir[0], tip[1] + reach * dir[1]];
        let rect = grid.rect_um(
            tip[0].min(end[0]) - rmax,
            tip[1].min(end[1]) - rmax,
            tip[0].max(end[0]) + rmax,
            tip[1].max(end[1]) + rmax,
        );
        let mut layer = Layer::new(rect);
        if rect.is_empty() {
            return layer;
        }
        let margin = upp * std::f64::consts::SQRT_2;
        for j in 0..rect.h {
            for i in 0..rect.w {
                let (px, py) = (rect.x0 + i, rect.y0 + j);
                let (xc, yc) = ((px as f64 + 0.5) * upp, (py as f64 + 0.5) * upp);
                // Quick reject: well outside the widest the glass gets here.
                let (dx, dy) = (xc - tip[0], yc - tip[1]);
                let s = dx * dir[0] + dy * dir[1];
                let u = -dx * dir[1] + dy * dir[0];
                if s < -margin || u.abs() > rmax + margin {
                    continue;
                }
                let (mut m, mut n) = (0.0f32, 0u32);
                for sy in 0..SS {
                    for sx in 0..SS {
                        let x = (px as f64 + (sx as f64 + 0.5) / SS as f64) * upp;
                        let y = (py as f64 + (sy as f64 + 0.5) / SS as f64) * upp;
                        let (v, _) = self.locate(tip, dir, x, y);
                        if v <= 1.0 {
                            m += self.profile(v) - 1.0;
                            n += 1;
                        }
                    }
                }
                if n > 0 {
                    let k = j * rect.w + i;
                    layer.m[k] = m / (SS * SS) as f32;
                    layer.cover[k] = n as f32 / (SS * SS) as f32;
                    layer.z[k] = (z_tip + s.max(0.0) * slope) as f32;
                }
            }
        }
        layer
    }
}

/// A transparent microsphere resting on the glass plate.
#[derive(Debug, Clone)]
pub struct Sphere {
    pub center_um: [f64; 3],
    pub radius_um: f64,
    pub velocity_um_s: [f64; 3],
}

impl Sphere {
    /// Transmission at `v = ρ/R`: bright focus spot in the centre, a faintly
    /// darker body, a dark rim where refraction sends light out of the aperture.
    fn profile(v: f64) -> f32 {
        if v < 0.22 {
            1.45
        } else if v < 0.8 {
            0.93
        } else {
            0.38
        }
    }

    fn rasterise(&self, grid: &Grid, offset: [f64; 3]) -> Layer {
        let c = [self.center_um[0] + offset[0], self.center_um[1] + offset[1]];
        let z = (self.center_um[2] + offset[2]) as f32;
        let r = self.radius_um;
        let rect = grid.rect_um(c[0] - r, c[1] - r, c[0] + r, c[1] + r);
        let mut layer = Layer::new(rect);
        let upp = grid.um_per_px;
        for j in 0..rect.h {
            for i in 0..rect.w {
                let (px, py) = (rect.x0 + i, rect.y0 + j);
                let (mut m, mut n) = (0.0f32, 0u32);
                for sy in 0..SS {
                    for sx in 0..SS {
                        let x = (px as f64 + (sx as f64 + 0.5) / SS as f64) * upp - c[0];
                        let y = (py as f64 + (sy as f64 + 0.5) / SS as f64) * upp - c[1];
                        let v = (x * x + y * y).sqrt() / r;
                        if v <= 1.0 {
                            m += Self::profile(v) - 1.0;
                            n += 1;
                        }
                    }
                }
                if n > 0 {
                    let k = j * rect.w + i;
                    layer.m[k] = m / (SS * SS) as f32;
                    layer.cover[k] = n as f32 / (SS * SS) as f32;
                    layer.z[k] = z;
                }
            }
        }
        layer
    }
}

/// One object of the scene.
#[derive(Debug, Clone)]
pub enum Object {
    Surface(Surface),
    Glass(Glass),
    Sphere(Sphere),
    Plate(Plate),
}

impl Object {
    pub fn velocity_um_s(&self) -> [f64; 3] {
        match self {
            Object::Surface(_) | Object::Plate(_) => [0.0; 3],
            Object::Glass(g) => g.velocity_um_s,
            Object::Sphere(s) => s.velocity_um_s,
        }
    }

    pub fn is_static(&self) -> bool {
        self.velocity_um_s() == [0.0; 3]
    }

    /// The object rasterised `dt` seconds after the truth time.
    pub fn rasterise(&self, grid: &Grid, dt: f64) -> Layer {
        let v = self.velocity_um_s();
        let off = [v[0] * dt, v[1] * dt, v[2] * dt];
        match self {
            Object::Surface(s) => s.rasterise(grid),
            Object::Glass(g) => g.rasterise(grid, off),
            Object::Sphere(s) => s.rasterise(grid, off),
            Object::Plate(p) => p.rasterise(grid),
        }
    }

    /// Whether the truth depth takes this object alone where it covers a
    /// pixel, whatever lies behind (a mostly opaque plate).
    pub fn occludes(&self) -> bool {
        matches!(self, Object::Plate(_))
    }
}

/// The smooth illumination of the background: vignetting and a slow drift.
#[derive(Debug, Clone)]
pub struct Illumination {
    pub seed: u64,
    /// Relative fall-off of the brightness from the centre to the corners.
    pub vignetting: f64,
    /// Amplitude of the slow value-noise drift of the brightness.
    pub drift: f64,
}

impl Illumination {
    pub fn image(&self, grid: &Grid) -> Vec<f32> {
        let (w, h) = (grid.width, grid.height);
        let (cx, cy) = (w as f64 / 2.0, h as f64 / 2.0);
        let r2 = cx * cx + cy * cy;
        let mut out = Vec::with_capacity(w * h);
        for j in 0..h {
            for i in 0..w {
                let (dx, dy) = (i as f64 + 0.5 - cx, j as f64 + 0.5 - cy);
                let (x, y) = (
                    (i as f64 + 0.5) * grid.um_per_px,
                    (j as f64 + 0.5) * grid.um_per_px,
                );
                let v = 1.0 - self.vignetting * (dx * dx + dy * dy) / r2
                    + self.drift * value_noise(self.seed, x / 250.0, y / 250.0) as f64;
                out.push(v as f32);
            }
        }
        out
    }
}

/// A laid-out scene.
#[derive(Debug, Clone)]
pub struct SceneModel {
    pub illumination: Illumination,
    /// Drawn in order; transmission multiplies, so the order only decides
    /// which object the truth depth names where two overlap.
    pub objects: Vec<Object>,
    /// z of the glass plate the spheres rest on, if any.
    pub plate_z_um: Option<f64>,
}

impl SceneModel {
    pub fn surface(&self) -> Option<&Surface> {
        self.objects.iter().find_map(|o| match o {
            Object::Surface(s) => Some(s),
            _ => None,
        })
    }
}

/// A glass element of `kind` with a seeded tip radius, taper and width and an
/// inclination drawn from `inclination` (degrees).
pub fn glass(
    name: &str,
    kind: GlassKind,
    tip: [f64; 3],
    direction_deg: f64,
    inclination: (f64, f64),
    rng: &mut Rng,
) -> Glass {
    let (rt, taper, rmax) = match kind {
        GlassKind::Finger => (
            rng.range(0.4, 0.8),
            rng.range(0.06, 0.10),
            rng.range(15.0, 25.0),
        ),
        GlassKind::Pipette => (
            rng.range(3.0, 6.0),
            rng.range(0.02, 0.04),
            rng.range(12.0, 20.0),
        ),
    };
    Glass {
        name: name.to_string(),
        kind,
        tip_um: tip,
        direction_deg,
        inclination_deg: rng.range(inclination.0, inclination.1),
        tip_radius_um: rt,
        taper,
        max_radius_um: rmax,
        velocity_um_s: [0.0; 3],
    }
}

/// Lays out the scene of `cfg` from its seed. `z_top` is the z of the last
/// focal plane, so the reachable depths are `[0, z_top]`.
pub fn build(cfg: &SimConfig, grid: &Grid, z_top: f64) -> SceneModel {
    let mut rng = Rng::stream(cfg.seed, &[0x5CE7E]);
    let (wu, hu) = (
        grid.width as f64 * grid.um_per_px,
        grid.height as f64 * grid.um_per_px,
    );
    let illumination = Illumination {
        seed: rng.next_u64(),
        vignetting: rng.range(0.05, 0.15),
        drift: rng.range(0.01, 0.04),
    };
    let mut objects = Vec::new();
    let mut plate_z_um = None;
    let glass_v = cfg.motion.glass_um_s;
    let sphere_v = cfg.motion.spheres_um_s;
    let fov = wu.min(hu);
    match cfg.scene {
        Scene::Surface => {
            let (lo, hi) = (0.1 * z_top, 0.9 * z_top);
            objects.push(Object::Surface(Surface::random(&mut rng, grid, lo, hi)));
        }
        Scene::Spheres => {
            let n = 3 + (rng.next_u64() % 4) as usize;
            let dmax = (0.35 * fov).clamp(10.0, 100.0);
            let mut spheres: Vec<Sphere> = Vec::new();
            for _ in 0..n {
                let r = rng.range(10.0, dmax) / 2.0;
                for _try in 0..200 {
                    let c = [rng.range(r, wu - r), rng.range(r, hu - r)];
                    let free = spheres.iter().all(|s| {
                        let (dx, dy) = (s.center_um[0] - c[0], s.center_um[1] - c[1]);
                        (dx * dx + dy * dy).sqrt() > s.radius_um + r + 2.0
                    });
                    if free {
                        spheres.push(Sphere {
                            center_um: [c[0], c[1], 0.0],
                            radius_um: r,
                            velocity_um_s: sphere_v,
                        });
                        break;
                    }
                }
            }
            // One plate under all: centre the spheres' centres in the sweep.
            if spheres.is_empty() {
                spheres.push(Sphere {
                    center_um: [wu / 2.0, hu / 2.0, 0.0],
                    radius_um: 0.25 * fov,
                    velocity_um_s: sphere_v,
                });
            }
            let rmin = spheres
                .iter()
                .map(|s| s.radius_um)
                .fold(f64::INFINITY, f64::min);
            let rmax = spheres.iter().map(|s| s.radius_um).fold(0.0, f64::max);
            let plate = rng.range(0.4, 0.6) * z_top - (rmin + rmax) / 2.0;
            for s in &mut spheres {
                s.center_um[2] = plate + s.radius_um;
            }
            plate_z_um = Some(plate);
            objects.extend(spheres.into_iter().map(Object::Sphere));
        }
        Scene::Microhand => {
            // Paper B Fig. 6/13a: two fingers, tips up, leaning toward each
            // other, at about the level of a microsphere lying beside them.
            let cx = 0.62 * wu;
            let gap = rng.range(15.0, 50.0);
            let tip_y = rng.range(0.35, 0.45) * hu;
            let z_left = rng.range(0.3, 0.5) * z_top;
            let z_right = z_left + rng.range(-6.0, 6.0);
            let mut left = glass(
                "left",
                GlassKind::Finger,
                [cx - gap / 2.0, tip_y + rng.range(-5.0, 5.0), z_left],
                90.0 + rng.range(5.0, 15.0),
                (8.0, 20.0),
                &mut rng,
            );
            let mut right = glass(
                "right",
                GlassKind::Finger,
                [cx + gap / 2.0, tip_y + rng.range(-5.0, 5.0), z_right],
                90.0 - rng.range(5.0, 15.0),
                (8.0, 20.0),
                &mut rng,
            );
            left.velocity_um_s = glass_v;
            right.velocity_um_s = glass_v;
            let seeded = rng.range(20.0, 96.0);
            let d = cfg
                .sphere_diameter_um
                .unwrap_or(seeded)
                .min(0.3 * fov)
                .max(10.0);
            let r = d / 2.0;
            let zc = (z_left + z_right) / 2.0;
            let sphere = Sphere {
                center_um: [rng.range(0.18, 0.26) * wu, rng.range(0.3, 0.45) * hu, zc],
                radius_um: r,
                velocity_um_s: sphere_v,
            };
            plate_z_um = Some(zc - r);
            objects.push(Object::Sphere(sphere));
            objects.push(Object::Glass(left));
            objects.push(Object::Glass(right));
        }
        Scene::Needles => {
            // Paper A §III.D: from the right, tips at the left end; the upper
            // glass is 100–200 µm above the lower one.
            let z_lower = rng.range(0.1, 0.25) * z_top;
            let z_upper = z_lower + rng.range(100.0, 200.0);
            let mut lower = glass(
                "lower",
                GlassKind::Finger,
                [
                    rng.range(0.3, 0.45) * wu,
                    rng.range(0.6, 0.72) * hu,
                    z_lower,
                ],
                rng.range(-8.0, 8.0),
                (3.0, 10.0),
                &mut rng,
            );
            let mut upper = glass(
                "upper",
                GlassKind::Finger,
                [
                    rng.range(0.3, 0.45) * wu,
                    rng.range(0.28, 0.4) * hu,
                    z_upper,
                ],
                rng.range(-8.0, 8.0),
                (3.0, 10.0),
                &mut rng,
            );
            for g in [&mut lower, &mut upper] {
                g.taper = rng.range(0.08, 0.14);
                g.max_radius_um = 40.0;
                g.velocity_um_s = glass_v;
            }
            objects.push(Object::Glass(lower));
            objects.push(Object::Glass(upper));
        }
        Scene::Occlusion => {
            // A flat specimen low in the sweep and a near, mostly opaque
            // textured plate high in it, with a straight edge and a curved
            // one: frames focused on the specimen show the plate's blur
            // spread over it (the halo test of docs/accuracy.md).
            let back = Surface::flat(&mut rng, grid, 0.2 * z_top, 1.0, 0.6);
            objects.push(Object::Surface(back));
            let texture = Surface::flat(&mut rng, grid, 0.75 * z_top, 0.5, 0.7);
            objects.push(Object::Plate(Plate {
                texture,
                edge_x_um: 0.45 * wu,
                disc_centre_um: [0.73 * wu, 0.62 * hu],
                disc_radius_um: 0.13 * fov,
            }));
        }
    }
    if cfg.pipette {
        // Round tip pointing up the image (paper B §3.1.4), at the right side.
        let mut p = glass(
            "pipette",
            GlassKind::Pipette,
            [
                0.88 * wu,
                rng.range(0.45, 0.55) * hu,
                rng.range(0.3, 0.6) * z_top,
            ],
            90.0 + rng.range(-5.0, 5.0),
            (5.0, 15.0),
            &mut rng,
        );
        p.velocity_um_s = glass_v;
        objects.push(Object::Glass(p));
    }
    SceneModel {
        illumination,
        objects,
        plate_z_um,
    }
}
