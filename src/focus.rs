//! Focus measures, defined exactly. This module knows no device: it is the
//! specification both backends are tested against.
//!
//! The Image Quality Measure of paper A Eq. (1) (Hatta et al., after Ohba's
//! Micro VR camera), with dispersion radius `r` (the paper's Lc = Lr) and area
//! radius `a` (the paper's 5×5 area is `a = 2`):
//!
//! ```text
//! D(x,y)   = Σ_{|p|≤r, |q|≤r} | I(x,y) − I(clamp(x+p), clamp(y+q)) |
//! IQM(x,y) = Σ_{|i|≤a, |j|≤a} D(clamp(x+i), clamp(y+j))
//! ```
//!
//! computed in unsigned integers. Reads outside the image clamp to the nearest
//! edge pixel. The paper's `1/D` normalisation is a constant and is left out.

use crate::error::{Error, Result};
use crate::frame::{FrameView, PixelFormat};

/// Largest dispersion radius accepted.
pub const MAX_DISPERSION_RADIUS: u32 = 8;
/// Largest area radius accepted.
pub const MAX_AREA_RADIUS: u32 = 16;

/// Parameters of the IQM focus measure (paper A Eq. 1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct FocusParams {
    /// Dispersion radius r: D compares a pixel with its (2r+1)² neighbourhood.
    pub dispersion_radius: u32,
    /// Area radius a: IQM sums D over a (2a+1)² area.
    pub area_radius: u32,
}

impl Default for FocusParams {
    /// The paper's setting: 3×3 differences, 5×5 area.
    fn default() -> Self {
        FocusParams {
            dispersion_radius: 1,
            area_radius: 2,
        }
    }
}

impl FocusParams {
    /// The largest IQM value any pixel can reach for samples up to `max_value`.
    pub fn max_iqm(&self, max_value: u32) -> u64 {
        let r = self.dispersion_radius as u64;
        let a = self.area_radius as u64;
        ((2 * r + 1).pow(2) - 1) * max_value as u64 * (2 * a + 1).pow(2)
    }

    /// Checks the radii, and that IQM fits in u32 for this pixel format.
    pub fn validate(&self, format: PixelFormat) -> Result<()> {
        if self.dispersion_radius == 0 || self.dispersion_radius > MAX_DISPERSION_RADIUS {
            return Err(Error::InvalidParameter(format!(
                "dispersion radius {} is out of range 1..={MAX_DISPERSION_RADIUS}",
                self.dispersion_radius
            )));
        }
        if self.area_radius > MAX_AREA_RADIUS {
            return Err(Error::InvalidParameter(format!(
                "area radius {} is out of range 0..={MAX_AREA_RADIUS}",
                self.area_radius
            )));
        }
        let max = self.max_iqm(format.max_value());
        if max >= u32::MAX as u64 {
            return Err(Error::InvalidParameter(format!(
                "dispersion radius {} with area radius {} can overflow 32-bit IQM for {format:?} input",
                self.dispersion_radius, self.area_radius
            )));
        }
        Ok(())
    }
}

#[inline]
fn clamp_coord(v: i64, n: u32) -> usize {
    v.clamp(0, n as i64 - 1) as usize
}

/// D(x, y) straight from paper A Eq. (1): the sum of absolute differences between
/// a pixel and its (2r+1)² neighbourhood, edges clamped. Slow and obviously right.
pub fn dispersion_reference(frame: &FrameView<'_>, r: u32, x: u32, y: u32) -> u32 {
    let (w, h) = (frame.width(), frame.height());
    let at =
        |xx: i64, yy: i64| frame.focus_value(clamp_coord(yy, h) * w as usize + clamp_coord(xx, w));
    let c = at(x as i64, y as i64);
    let r = r as i64;
    let mut d = 0u32;
    for q in -r..=r {
        for p in -r..=r {
            d += c.abs_diff(at(x as i64 + p, y as i64 + q));
        }
    }
    d
}

/// IQM(x, y) straight from paper A Eq. (1): D summed over the (2a+1)² area,
/// edges clamped. Slow and obviously right; the fast paths are tested against it.
pub fn iqm_reference(frame: &FrameView<'_>, params: &FocusParams, x: u32, y: u32) -> u32 {
    let (w, h) = (frame.width(), frame.height());
    let a = params.area_radius as i64;
    let mut s = 0u32;
    for j in -a..=a {
        for i in -a..=a {
            let xx = clamp_coord(x as i64 + i, w) as u32;
            let yy = clamp_coord(y as i64 + j, h) as u32;
            s += dispersion_reference(frame, params.dispersion_radius, xx, yy);
        }
    }
    s
}

/// The IQM of every pixel of a frame, by [`iqm_reference`].
pub fn iqm_map_reference(frame: &FrameView<'_>, params: &FocusParams) -> Vec<u32> {
    let (w, h) = (frame.width(), frame.height());
    let mut out = Vec::with_capacity(w as usize * h as usize);
    for y in 0..h {
        for x in 0..w {
            out.push(iqm_reference(frame, params, x, y));
        }
    }
    out
}
