//! Circles by the Hough gradient method (the method of OpenCV's
//! `HOUGH_GRADIENT`; paper B §3.2 finds microspheres this way): Canny
//! edges vote along their gradient for centres at every radius in range,
//! accumulator peaks become centre candidates, and each candidate's radius
//! is the one whose circle has the most edge support around it, refined by
//! a least-squares circle fit of the supporting edge pixels.
//!
//! imageproc has no circle detector, so it is written here.

use super::{canny, invalid, sobel_gradients, GrayImage};
use crate::error::Result;

/// Which contour of concentric circles a centre reports.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, Default, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "snake_case")]
pub enum RadiusChoice {
    /// The radius with the most edge support (OpenCV's choice).
    BestSupported,
    /// The largest radius whose support is at least half the best one's and
    /// above `min_support`: the outer contour of a ring (a microsphere's
    /// dark rim around a bright centre).
    #[default]
    Outermost,
}

/// Options of [`hough_circles`]. Lengths in pixels.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct HoughParams {
    pub min_radius_px: f64,
    pub max_radius_px: f64,
    /// Smallest distance between two reported centres.
    pub min_dist_px: f64,
    /// Canny hysteresis thresholds on the Sobel magnitude (see
    /// [`super::canny`]; a step of s grey levels gives about 4·s).
    pub canny_low: f32,
    pub canny_high: f32,
    /// Votes a centre needs in the accumulator (each edge pixel casts one
    /// vote per radius along each direction of its gradient), as OpenCV's
    /// `param2`.
    pub accumulator_threshold: f64,
    /// Fraction of the visible circumference that must have edge support.
    pub min_support: f64,
    /// Fraction of the circumference that must lie inside the image.
    pub min_visible_fraction: f64,
    /// At most this many circles are reported.
    pub max_circles: usize,
    pub radius_choice: RadiusChoice,
}

impl Default for HoughParams {
    fn default() -> Self {
        HoughParams {
            min_radius_px: 5.0,
            max_radius_px: 80.0,
            min_dist_px: 10.0,
            canny_low: 40.0,
            canny_high: 100.0,
            accumulator_threshold: 20.0,
            min_support: 0.5,
            min_visible_fraction: 0.4,
            max_circles: 16,
            radius_choice: RadiusChoice::Outermost,
        }
    }
}

impl HoughParams {
    fn validate(&self) -> Result<()> {
        let fin = [
            self.min_radius_px,
            self.max_radius_px,
            self.min_dist_px,
            self.accumulator_threshold,
            self.min_support,
            self.min_visible_fraction,
        ]
        .iter()
        .all(|v| v.is_finite());
        let ok = fin
            && self.min_radius_px >= 0.0
            && self.max_radius_px >= 1.0
            && self.min_radius_px <= self.max_radius_px
            && self.min_dist_px >= 0.0
            && self.accumulator_threshold >= 0.0
            && (0.0..=1.0).contains(&self.min_support)
            && (0.0..=1.0).contains(&self.min_visible_fraction);
        if ok {
            Ok(())
        } else {
            Err(invalid(format!(
                "hough_circles: {self:?} needs finite values, 0 <= min radius <= max radius (>= 1), non-negative distance and threshold, fractions in [0, 1]"
            )))
        }
    }
}

/// A detected circle. Centre (column, row), pixel centres at integers.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Circle {
    pub center: [f64; 2],
    pub radius: f64,
    /// Fraction of the whole circumference with edge support (radial edge
    /// pixels within 1 px of the circle), in [0, 1]; at most
    /// `visible_fraction`.
    pub support: f64,
    /// Fraction of the circumference inside the image, in [0, 1].
    pub visible_fraction: f64,
    /// Accumulator votes of its centre.
    pub votes: f64,
}

impl Circle {
    /// `true` when the whole circle lies inside a `width`×`height` image
    /// (pixel edges at −0.5 and width − 0.5).
    pub fn inside(&self, width: u32, height: u32) -> bool {
        self.center[0] - self.radius >= -0.5
            && self.center[1] - self.radius >= -0.5
            && self.center[0] + self.radius <= width as f64 - 0.5
            && self.center[1] + self.radius <= height as f64 - 0.5
    }

    /// Support over the visible part of the circumference, in [0, 1].
    pub fn visible_support(&self) -> f64 {
        if self.visible_fraction > 0.0 {
            (self.support / self.visible_fraction).min(1.0)
        } else {
            0.0
        }
    }
}

/// Circles of `image` by the Hough gradient method, the best supported
/// first. Centres lie inside the image; a circle cut by the border is found
/// while `min_visible_fraction` of it is visible and `min_support` of that
/// part has edges (see [`Circle::inside`]). An image without edges gives no
/// circle; invalid parameters a typed error.
pub fn hough_circles(image: &GrayImage, params: &HoughParams) -> Result<Vec<Circle>> {
    params.validate()?;
    let (w, h) = image.dimensions();
    let edges = canny(image, params.canny_low, params.canny_high)?;
    if w < 3 || h < 3 || params.max_circles == 0 {
        return Ok(Vec::new());
    }
    let blurred = imageproc::filter::gaussian_blur_f32(image, 1.0);
    let g = sobel_gradients(&blurred);
    let (wi, hi) = (w as i64, h as i64);
    let r_max = params.max_radius_px.min((w as f64).hypot(h as f64));
    let r_min = params.min_radius_px.min(r_max);
    let (r_lo, r_hi) = (r_min.ceil().max(1.0) as i64, r_max.floor() as i64);

    // 1. Votes along both directions of the gradient.
    let mut acc = vec![0u32; (w * h) as usize];
    let mut edge_px = Vec::new();
    for (i, &e) in edges.iter().enumerate() {
        if e == 0 {
            continue;
        }
        let (gx, gy) = (g.gx[i] as f64, g.gy[i] as f64);
        let m = gx.hypot(gy);
        if m <= 0.0 {
            continue;
        }
        edge_px.push(i);
        let (x, y) = ((i as i64 % wi) as f64, (i as i64 / wi) as f64);
        let (ux, uy) = (gx / m, gy / m);
        for s in [-1.0, 1.0] {
            for r in r_lo..=r_hi {
                let cx = (x + s * r as f64 * ux).round() as i64;
                let cy = (y + s * r as f64 * uy).round() as i64;
                if cx < 0 || cy < 0 || cx >= wi || cy >= hi {
                    break;
                }
                acc[(cy * wi + cx) as usize] += 1;
            }
        }
    }
    if edge_px.is_empty() {
        return Ok(Vec::new());
    }

    // 2. Centre candidates: 3×3 local maxima above the threshold, most
    // votes first (the first in raster order among equal neighbours).
    let mut cands = Vec::new();
    for y in 0..hi {
        for x in 0..wi {
            let v = acc[(y * wi + x) as usize];
            if (v as f64) < params.accumulator_threshold.max(1.0) {
                continue;
            }
            let mut peak = true;
            for (dx, dy) in [
                (-1, -1),
                (0, -1),
                (1, -1),
                (-1, 0),
                (1, 0),
                (-1, 1),
                (0, 1),
                (1, 1),
            ] {
                let (nx, ny) = (x + dx, y + dy);
                if nx < 0 || ny < 0 || nx >= wi || ny >= hi {
                    continue;
                }
                let n = acc[(ny * wi + nx) as usize];
                let earlier = dy < 0 || (dy == 0 && dx < 0);
                if n > v || (earlier && n == v) {
                    peak = false;
                    break;
                }
            }
            if peak {
                cands.push((v, x, y));
            }
        }
    }
    cands.sort_by(|a, b| b.0.cmp(&a.0).then((a.2, a.1).cmp(&(b.2, b.1))));
    cands.truncate(20 * params.max_circles + 64);

    // 3. Radius and refinement per candidate.
    let ctx = Ctx {
        edges: &edges,
        g: &g,
        w: wi,
        h: hi,
        r_min,
        r_max,
    };
    let mut found: Vec<Circle> = Vec::new();
    let far = |c: &[f64; 2], found: &[Circle]| {
        found
            .iter()
            .all(|f| (f.center[0] - c[0]).hypot(f.center[1] - c[1]) >= params.min_dist_px)
    };
    for (v, x, y) in cands {
        if found.len() >= params.max_circles {
            break;
        }
        let c0 = centroid3(&acc, wi, hi, x, y);
        if !far(&c0, &found) {
            continue;
        }
        let Some(mut circle) = ctx.radius_at(c0, params) else {
            continue;
        };
        circle.votes = v as f64;
        if circle.visible_fraction >= params.min_visible_fraction
            && circle.visible_support() >= params.min_support
            && far(&circle.center, &found)
        {
            found.push(circle);
        }
    }
    found.sort_by(|a, b| b.support.total_cmp(&a.support));
    Ok(found)
}

/// The vote-weighted centroid of the 3×3 accumulator cells around a peak.
fn centroid3(acc: &[u32], w: i64, h: i64, x: i64, y: i64) -> [f64; 2] {
    let (mut s, mut sx, mut sy) = (0.0, 0.0, 0.0);
    for ny in (y - 1).max(0)..=(y + 1).min(h - 1) {
        for nx in (x - 1).max(0)..=(x + 1).min(w - 1) {
            let v = acc[(ny * w + nx) as usize] as f64;
            s += v;
            sx += v * nx as f64;
            sy += v * ny as f64;
        }
    }
    [sx / s, sy / s]
}

struct Ctx<'a> {
    edges: &'a GrayImage,
    g: &'a super::Gradients,
    w: i64,
    h: i64,
    r_min: f64,
    r_max: f64,
}

/// An edge pixel near a candidate centre: its distance and angle.
#[derive(Clone, Copy)]
struct Near {
    x: f64,
    y: f64,
    d: f64,
    angle: f64,
}

impl Ctx<'_> {
    /// Edge pixels within [lo, hi] of `c` whose gradient is within 30° of
    /// radial (either sign), sorted by distance.
    fn near(&self, c: [f64; 2], lo: f64, hi: f64) -> Vec<Near> {
        let mut out = Vec::new();
        let (x0, x1) = (
            (c[0] - hi).floor().max(0.0) as i64,
            (c[0] + hi).ceil().min((self.w - 1) as f64) as i64,
        );
        let (y0, y1) = (
            (c[1] - hi).floor().max(0.0) as i64,
            (c[1] + hi).ceil().min((self.h - 1) as f64) as i64,
        );
        let raw = self.edges.as_raw();
        for y in y0..=y1 {
            for x in x0..=x1 {
                let i = (y * self.w + x) as usize;
                if raw[i] == 0 {
                    continue;
                }
                let (dx, dy) = (x as f64 - c[0], y as f64 - c[1]);
                let d = dx.hypot(dy);
                if d < lo || d > hi || d == 0.0 {
                    continue;
                }
                let (gx, gy) = (self.g.gx[i] as f64, self.g.gy[i] as f64);
                let m = gx.hypot(gy);
                if m == 0.0 || (gx * dx + gy * dy).abs() < 0.866 * m * d {
                    continue;
                }
                out.push(Near {
                    x: x as f64,
                    y: y as f64,
                    d,
                    angle: dy.atan2(dx),
                });
            }
        }
        out.sort_by(|a, b| a.d.total_cmp(&b.d));
        out
    }

    /// Angular support of the circle (c, r) from `near` (sorted): fraction of
    /// the circumference's ~2 px arcs holding an edge pixel within 1 px of
    /// it, and the fraction of those arcs inside the image.
    fn support(&self, near: &[Near], c: [f64; 2], r: f64) -> (f64, f64) {
        let bins = ((std::f64::consts::TAU * r / 2.0).round() as usize).clamp(8, 1440);
        let mut hit = vec![false; bins];
        let lo = near.partition_point(|n| n.d < r - 1.0);
        for n in near[lo..].iter().take_while(|n| n.d <= r + 1.0) {
            let b =
                ((n.angle + std::f64::consts::PI) / std::f64::consts::TAU * bins as f64) as usize;
            hit[b.min(bins - 1)] = true;
        }
        let mut visible = 0usize;
        for b in 0..bins {
            let a = (b as f64 + 0.5) / bins as f64 * std::f64::consts::TAU - std::f64::consts::PI;
            let (px, py) = (c[0] + r * a.cos(), c[1] + r * a.sin());
            if px >= -0.5 && py >= -0.5 && px <= self.w as f64 - 0.5 && py <= self.h as f64 - 0.5 {
                visible += 1;
            }
        }
        let covered = hit.iter().filter(|&&h| h).count();
        (covered as f64 / bins as f64, visible as f64 / bins as f64)
    }

    /// The radius for a centre candidate, then a least-squares refinement
    /// of centre and radius on the supporting pixels.
    fn radius_at(&self, c0: [f64; 2], p: &HoughParams) -> Option<Circle> {
        let near = self.near(c0, (self.r_min - 1.5).max(0.5), self.r_max + 1.5);
        if near.len() < 3 {
            return None;
        }
        // Support at each radius on a 0.5 px grid.
        let steps = ((self.r_max - self.r_min) / 0.5).floor() as usize;
        let prof: Vec<(f64, f64, f64)> = (0..=steps)
            .map(|k| {
                let r = (self.r_min + 0.5 * k as f64).max(1.0);
                let (s, v) = self.support(&near, c0, r);
                (r, s, v)
            })
            .collect();
        let best = prof.iter().copied().max_by(|a, b| a.1.total_cmp(&b.1))?;
        let mut r = best.0;
        if p.radius_choice == RadiusChoice::Outermost {
            let ok = |k: usize| {
                let (_, s, v) = prof[k];
                let local =
                    (k == 0 || prof[k - 1].1 <= s) && (k + 1 == prof.len() || prof[k + 1].1 <= s);
                local && s >= 0.5 * best.1 && v > 0.0 && s / v >= p.min_support
            };
            if let Some(k) = (0..prof.len()).rev().find(|&k| ok(k)) {
                r = prof[k].0;
            }
        }
        // Refine: fit the pixels within 1.5 px of the circle, twice.
        let mut c = c0;
        for _ in 0..2 {
            let band: Vec<[f64; 2]> = self
                .near(c, (r - 1.5).max(0.5), r + 1.5)
                .iter()
                .map(|n| [n.x, n.y])
                .collect();
            match fit_circle(&band) {
                Some((fc, fr))
                    if (fc[0] - c[0]).hypot(fc[1] - c[1]) <= 2.0
                        && (fr - r).abs() <= 2.0
                        && fr >= self.r_min - 0.5
                        && fr <= self.r_max + 0.5 =>
                {
                    c = fc;
                    r = fr;
                }
                _ => break,
            }
        }
        let near = self.near(c, (r - 1.5).max(0.5), r + 1.5);
        let (support, visible_fraction) = self.support(&near, c, r);
        Some(Circle {
            center: c,
            radius: r,
            support,
            visible_fraction,
            votes: 0.0,
        })
    }
}

/// Algebraic (Kåsa) least-squares circle: minimises
/// Σ (x² + y² + D·x + E·y + F)², centred on the points' mean for
/// conditioning. `None` with fewer than 3 points or collinear points.
pub(crate) fn fit_circle(pts: &[[f64; 2]]) -> Option<([f64; 2], f64)> {
    if pts.len() < 3 {
        return None;
    }
    let n = pts.len() as f64;
    let mx = pts.iter().map(|p| p[0]).sum::<f64>() / n;
    let my = pts.iter().map(|p| p[1]).sum::<f64>() / n;
    // Normal equations of [u v 1]·[D E F]ᵀ = −(u² + v²).
    let (mut suu, mut svv, mut suv, mut su, mut sv) = (0.0, 0.0, 0.0, 0.0, 0.0);
    let (mut bu, mut bv, mut b1) = (0.0, 0.0, 0.0);
    for p in pts {
        let (u, v) = (p[0] - mx, p[1] - my);
        let z = u * u + v * v;
        suu += u * u;
        svv += v * v;
        suv += u * v;
        su += u;
        sv += v;
        bu -= z * u;
        bv -= z * v;
        b1 -= z;
    }
    let m = nalgebra::Matrix3::new(suu, suv, su, suv, svv, sv, su, sv, n);
    let sol = m.lu().solve(&nalgebra::Vector3::new(bu, bv, b1))?;
    let (cu, cv) = (-sol[0] / 2.0, -sol[1] / 2.0);
    let r2 = cu * cu + cv * cv - sol[2];
    if !(r2 > 0.0 && r2.is_finite()) {
        return None;
    }
    Some(([cu + mx, cv + my], r2.sqrt()))
}
