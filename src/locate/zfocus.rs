//! Depth of a point from the focal stack, paper A §III.D: the partial images
//! centred on the point's (X, Y) are cut from every focal image (step 3), the
//! IQM of Eq. (1) is summed over each (step 4), and the image with the largest
//! total is the point's focal plane, the Z coordinate (step 5). The plane is
//! refined to sub-plane depth by the same 3-point Gaussian fit the stacker
//! uses for its depth map (parabola where a total is zero).

use super::Geometry;
use crate::error::{Error, Result};
use crate::focus::FocusParams;
use crate::frame::Frame;

/// The focus curve of a partial image across the sweep and its peak.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct FocusCurve {
    /// Total IQM of the partial image in each focal image, plane order.
    pub totals: Vec<u64>,
    /// The plane with the largest total (the lowest of equal ones).
    pub peak_plane: usize,
    /// `peak_plane` refined to sub-plane precision, planes.
    pub peak: f64,
    /// z of the peak, µm above plane 0.
    pub z_um: f64,
    /// `1 − mean/max` of the totals: 0 for a flat curve.
    pub confidence: f64,
}

/// Total IQM (paper A Eq. 1, edges clamped as in [`crate::focus::iqm_reference`])
/// of the `(2·half+1)²` window centred on `center_px` (clipped to the frame).
pub fn partial_iqm(frame: &Frame, center_px: [f64; 2], half: u32, params: &FocusParams) -> u64 {
    let view = frame.view();
    let (w, h) = (frame.width() as i64, frame.height() as i64);
    let (cx, cy) = (center_px[0].round() as i64, center_px[1].round() as i64);
    let h_ = half as i64;
    let (x0, x1) = ((cx - h_).max(0), (cx + h_).min(w - 1));
    let (y0, y1) = ((cy - h_).max(0), (cy + h_).min(h - 1));
    if x0 > x1 || y0 > y1 {
        return 0;
    }
    let (a, r) = (params.area_radius as i64, params.dispersion_radius as i64);
    // D over the window grown by the area radius (clamped): every clamped
    // coordinate an area sum can ask for lies inside it.
    let (ex0, ex1) = ((x0 - a).max(0), (x1 + a).min(w - 1));
    let (ey0, ey1) = ((y0 - a).max(0), (y1 + a).min(h - 1));
    let ew = (ex1 - ex0 + 1) as usize;
    let at =
        |x: i64, y: i64| view.focus_value((y.clamp(0, h - 1) * w + x.clamp(0, w - 1)) as usize);
    let mut d = vec![0u32; ew * (ey1 - ey0 + 1) as usize];
    for y in ey0..=ey1 {
        for x in ex0..=ex1 {
            let c = at(x, y);
            let mut s = 0u32;
            for q in -r..=r {
                for p in -r..=r {
                    s += c.abs_diff(at(x + p, y + q));
                }
            }
            d[(y - ey0) as usize * ew + (x - ex0) as usize] = s;
        }
    }
    let mut total = 0u64;
    for y in y0..=y1 {
        for x in x0..=x1 {
            for j in -a..=a {
                let yy = (y + j).clamp(0, h - 1);
                let row = (yy - ey0) as usize * ew;
                for i in -a..=a {
                    let xx = (x + i).clamp(0, w - 1);
                    total += d[row + (xx - ex0) as usize] as u64;
                }
            }
        }
    }
    total
}

/// The focus curve of the window at `center_px` over `frames` (plane order,
/// frame k at `k·d`) and its peak (paper A §III.D steps 3–5).
pub fn focus_curve(
    frames: &[Frame],
    center_px: [f64; 2],
    half: u32,
    params: &FocusParams,
    geom: &Geometry,
) -> Result<FocusCurve> {
    let first = frames.first().ok_or(Error::EmptyStack)?;
    for f in frames {
        if (f.width(), f.height()) != (first.width(), first.height()) {
            return Err(Error::SizeMismatch {
                want_w: first.width(),
                want_h: first.height(),
                got_w: f.width(),
                got_h: f.height(),
            });
        }
    }
    if !(center_px[0].is_finite() && center_px[1].is_finite()) {
        return Err(Error::InvalidParameter(format!(
            "partial image centre {center_px:?} is not finite"
        )));
    }
    let totals: Vec<u64> = {
        use rayon::prelude::*;
        frames
            .par_iter()
            .map(|f| partial_iqm(f, center_px, half, params))
            .collect()
    };
    Ok(curve_peak(totals, geom.plane_um()))
}

/// The peak of a focus curve: the lowest plane of the maximal total, refined
/// by the 3-point Gaussian (parabola where a neighbour is zero) where both
/// neighbours exist, offset clamped to ±½ plane.
pub fn curve_peak(totals: Vec<u64>, plane_um: f64) -> FocusCurve {
    let mut k = 0;
    for (i, &t) in totals.iter().enumerate() {
        if t > totals[k] {
            k = i;
        }
    }
    let mut peak = k as f64;
    if k > 0 && k + 1 < totals.len() {
        let (l, c, r) = (totals[k - 1] as f64, totals[k] as f64, totals[k + 1] as f64);
        let (num, den) = if l > 0.0 && c > 0.0 && r > 0.0 {
            let (l, c, r) = (l.ln(), c.ln(), r.ln());
            (l - r, 2.0 * (l - 2.0 * c + r))
        } else {
            (l - r, 2.0 * (l - 2.0 * c + r))
        };
        if den < 0.0 {
            peak += (num / den).clamp(-0.5, 0.5);
        }
    }
    let max = totals.get(k).copied().unwrap_or(0) as f64;
    let mean = totals.iter().map(|&t| t as f64).sum::<f64>() / totals.len().max(1) as f64;
    let confidence = if max > 0.0 { 1.0 - mean / max } else { 0.0 };
    FocusCurve {
        peak_plane: k,
        peak,
        z_um: peak * plane_um,
        confidence,
        totals,
    }
}
