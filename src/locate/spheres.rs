//! Paper B §3.2: microspheres. The outermost contour of a transparent sphere
//! in the AIF image is its equator, the circle through its centre
//! perpendicular to the optical axis, found by the Hough gradient method
//! ([`crate::vision::hough_circles`]); Contour-Depth Averaging (Eq. 4) puts
//! the centre's z at the mean z of the HEIGHT image along that contour,
//! `Z = (1/n_C) Σ_C H(x, y)·SWING/256`. The same average over the stacker's
//! sub-plane depth map is reported beside it (`z_depth_um`).
//!
//! The contour is sampled on a circle `contour_inset_px` inside the detected
//! radius: the detected edge is the outer border of the sphere's dark rim,
//! and the pixels just inside it belong to the sphere, while those on the
//! border mix in background without texture (whose HEIGHT is noise).

use super::{not_found, Geometry, SphereFound};
use crate::error::{Error, Result};
use crate::stack::StackResult;
use crate::vision::{self, Rect};

/// Options of the sphere search.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SphereParams {
    pub min_diameter_um: f64,
    pub max_diameter_um: f64,
    /// Smallest fraction of the circumference with edge support.
    pub min_support: f64,
    /// Where the contour is sampled, pixels inside the detected radius.
    pub contour_inset_px: f64,
    /// At most this many spheres are reported.
    pub max_spheres: usize,
    /// Only look inside this rectangle (a tracking window).
    pub window: Option<Rect>,
}

impl Default for SphereParams {
    fn default() -> Self {
        SphereParams {
            min_diameter_um: 8.0,
            max_diameter_um: 120.0,
            min_support: 0.5,
            contour_inset_px: 1.5,
            max_spheres: 16,
            window: None,
        }
    }
}

/// Contour-Depth Averaging, paper B Eq. (4): the mean over the pixels of
/// the circle (centre, radius in pixels) of `HEIGHT·SWING/256`, and the mean
/// of `depth_um` over the same pixels; `None` when no pixel of the circle
/// lies in the image. Each pixel of the contour counts once.
pub fn contour_depth_average(
    result: &StackResult,
    geom: &Geometry,
    center_px: [f64; 2],
    radius_px: f64,
) -> Option<(f64, f64, usize)> {
    let (w, h) = (result.width as i64, result.height as i64);
    let steps = ((2.0 * std::f64::consts::PI * radius_px).ceil() as usize * 2).max(8);
    let mut seen = std::collections::HashSet::new();
    let (mut sum_h, mut sum_d, mut n) = (0.0, 0.0, 0usize);
    for i in 0..steps {
        let t = i as f64 / steps as f64 * std::f64::consts::TAU;
        let x = (center_px[0] + radius_px * t.cos()).round() as i64;
        let y = (center_px[1] + radius_px * t.sin()).round() as i64;
        if x < 0 || y < 0 || x >= w || y >= h || !seen.insert((x, y)) {
            continue;
        }
        let k = (y * w + x) as usize;
        sum_h += geom.height_to_um(result.height_map[k] as f64);
        sum_d += result.depth_um[k] as f64;
        n += 1;
    }
    (n > 0).then(|| (sum_h / n as f64, sum_d / n as f64, n))
}

/// The microspheres of one sweep, the best supported first;
/// [`crate::Error::NotFound`] when there is none. Circles cut by the image
/// border are left out (their centre and Eq. 4's contour are incomplete).
pub fn locate_spheres(
    result: &StackResult,
    geom: &Geometry,
    params: &SphereParams,
) -> Result<Vec<SphereFound>> {
    geom.validate()?;
    let ok = params.min_diameter_um.is_finite()
        && params.min_diameter_um > 0.0
        && params.max_diameter_um >= params.min_diameter_um
        && params.max_diameter_um.is_finite()
        && (0.0..=1.0).contains(&params.min_support);
    if !ok {
        return Err(Error::InvalidParameter(format!(
            "spheres: diameters {}–{} µm and support {} are not a valid range",
            params.min_diameter_um, params.max_diameter_um, params.min_support
        )));
    }
    let gray = vision::to_gray8(&result.aif);
    let (w, h) = (gray.width(), gray.height());
    let win = params.window.unwrap_or(Rect::new(0, 0, w, h)).clip(w, h);
    if win.width < 8 || win.height < 8 {
        return Err(not_found("spheres: the search window is empty"));
    }
    let crop = image::imageops::crop_imm(&gray, win.x, win.y, win.width, win.height).to_image();
    let rmin = params.min_diameter_um / 2.0 / geom.um_per_px;
    let rmax = params.max_diameter_um / 2.0 / geom.um_per_px;
    let hough = vision::HoughParams {
        min_radius_px: rmin.max(2.0),
        max_radius_px: rmax.max(rmin.max(2.0)),
        min_dist_px: rmin.max(4.0),
        ..vision::HoughParams::default()
    };
    let mut found = Vec::new();
    for c in vision::hough_circles(&crop, &hough)? {
        if c.support < params.min_support {
            continue;
        }
        let center_px = [c.center[0] + win.x as f64, c.center[1] + win.y as f64];
        let inside = center_px[0] - c.radius >= 0.0
            && center_px[1] - c.radius >= 0.0
            && center_px[0] + c.radius <= (w - 1) as f64
            && center_px[1] + c.radius <= (h - 1) as f64;
        if !inside {
            continue;
        }
        let r_contour = (c.radius - params.contour_inset_px).max(1.0);
        let Some((z_h, z_d, _)) = contour_depth_average(result, geom, center_px, r_contour) else {
            continue;
        };
        let xy = geom.px_to_um(center_px);
        found.push(SphereFound {
            center_um: [xy[0], xy[1], z_h],
            radius_um: c.radius * geom.um_per_px,
            center_px,
            radius_px: c.radius,
            z_depth_um: z_d,
            confidence: c.support.clamp(0.0, 1.0),
        });
        if found.len() == params.max_spheres {
            break;
        }
    }
    if found.is_empty() {
        return Err(not_found("spheres: no complete circle in the AIF image"));
    }
    Ok(found)
}
