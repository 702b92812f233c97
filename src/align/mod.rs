//! Registration: every plane of a sweep brought into the reference plane's
//! geometry before its focus is measured.
//!
//! Real focal stacks from macro lenses, USB and stereo microscopes and most
//! non-telecentric objectives change scale (focus breathing) and position
//! (drift) from plane to plane; stacked as they are, an edge is taken from
//! several planes at several places (ghosts, terraces). The stream's
//! `align` stage (docs/design.md) is:
//!
//! 1. **Estimation** ([`estimate`]): for each plane, a 2-D transform to its
//!    neighbour towards the reference plane (neighbours share their defocus,
//!    so they match best), by ECC on a pyramid of reduced grey planes
//!    ([`ecc`]); the transforms are chained to the reference. A plane that
//!    cannot be aligned takes its neighbour's transform and is reported.
//! 2. **Warping** ([`warp`]): each frame resampled, bicubic (Catmull-Rom) in fixed point,
//!    into the reference geometry.
//!
//! A [`Transform`] maps a **reference pixel to a frame pixel** (the frame is
//! sampled there), in full-size pixel coordinates whose integers are pixel
//! centres.

pub mod ecc;
pub mod exposure;
pub mod gray;
pub mod table;
pub mod warp;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::frame::{Frame, Pixels};
use crate::stack::StackResult;

use ecc::{PairFit, Pyramid};
use gray::Gray;

/// Which transforms the estimation may find.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AlignModel {
    /// A shift (drift).
    Translation,
    /// Shift, rotation and one scale (drift and focus breathing).
    #[default]
    Similarity,
    /// Any 2×3 linear map (also shear and unequal scales).
    Affine,
}

impl std::str::FromStr for AlignModel {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "translation" => Ok(AlignModel::Translation),
            "similarity" => Ok(AlignModel::Similarity),
            "affine" => Ok(AlignModel::Affine),
            _ => Err(Error::InvalidParameter(format!(
                "alignment model {s:?}: expected translation, similarity or affine"
            ))),
        }
    }
}

/// Whether frames are aligned.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AlignMode {
    /// Estimate; warp only if some plane's transform moves an image corner
    /// by [`AUTO_THRESHOLD_PX`] or more (so aligned stacks stay bit-exact).
    #[default]
    Auto,
    /// Estimate and always warp.
    On,
    /// Neither estimate nor warp.
    None,
}

impl std::str::FromStr for AlignMode {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "auto" => Ok(AlignMode::Auto),
            "on" => Ok(AlignMode::On),
            "none" | "off" => Ok(AlignMode::None),
            _ => Err(Error::InvalidParameter(format!(
                "alignment mode {s:?}: expected auto, on or none"
            ))),
        }
    }
}

/// `auto` warps when a corner moves this far (px) in some plane.
pub const AUTO_THRESHOLD_PX: f64 = 0.5;

/// The estimation works on planes reduced to at most this long side.
pub const MAX_SIDE: usize = 512;

/// `auto`'s quick look works on planes reduced to at most this long side.
pub const QUICK_SIDE: usize = 64;

/// A neighbour pair whose transform moves no corner this far (px) counts
/// as still in `auto`'s decision: the estimate's own bias between planes of
/// different defocus is about 0.01 px a pair (measured on the simulator's
/// stacks, which do not move), and would otherwise add up over a long sweep.
pub const PAIR_DEADBAND_PX: f64 = 0.2;

/// `auto` leaves frames smaller than this (px, either side) alone: too few
/// pixels to tell a motion from a change of contrast (on the 120×20 test
/// frames whose bands change contrast from plane to plane it "found" one).
pub const AUTO_MIN_SIDE: u32 = 64;

/// The mode a stack of `n` planes of `width`×`height` runs in: alignment
/// needs two planes, and `auto` frames of [`AUTO_MIN_SIDE`] px or more.
pub fn effective_mode(mode: AlignMode, n: usize, width: u32, height: u32) -> AlignMode {
    match mode {
        _ if n < 2 => AlignMode::None,
        AlignMode::Auto if width.min(height) < AUTO_MIN_SIDE => AlignMode::None,
        m => m,
    }
}

/// A 2×3 affine map, reference pixel → frame pixel: `(u, v) = M·(x, y, 1)`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Transform {
    pub m: [[f64; 3]; 2],
}

impl Transform {
    pub const IDENTITY: Transform = Transform {
        m: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
    };

    pub fn translation(tx: f64, ty: f64) -> Self {
        Transform {
            m: [[1.0, 0.0, tx], [0.0, 1.0, ty]],
        }
    }

    /// Scale and rotation (radians, counter-clockwise in x-right, y-down
    /// pixels it turns clockwise on screen) about the origin, then a shift.
    pub fn similarity(scale: f64, angle: f64, tx: f64, ty: f64) -> Self {
        let (s, c) = angle.sin_cos();
        Transform {
            m: [[scale * c, -scale * s, tx], [scale * s, scale * c, ty]],
        }
    }

    /// The same map about the centre (cx, cy): `x ↦ c + S·R·(x − c) + t`.
    pub fn about(scale: f64, angle: f64, t: (f64, f64), c: (f64, f64)) -> Self {
        let r = Transform::similarity(scale, angle, 0.0, 0.0);
        let (u, v) = r.apply(c.0, c.1);
        Transform::similarity(scale, angle, c.0 - u + t.0, c.1 - v + t.1)
    }

    #[inline]
    pub fn apply(&self, x: f64, y: f64) -> (f64, f64) {
        let [[a, b, c], [d, e, f]] = self.m;
        (a * x + b * y + c, d * x + e * y + f)
    }

    /// `self ∘ other`: first `other`, then `self`.
    pub fn compose(&self, other: &Transform) -> Transform {
        let [[a, b, c], [d, e, f]] = self.m;
        let [[p, q, r], [s, t, u]] = other.m;
        Transform {
            m: [
                [a * p + b * s, a * q + b * t, a * r + b * u + c],
                [d * p + e * s, d * q + e * t, d * r + e * u + f],
            ],
        }
    }

    /// The inverse map (a singular one gives non-finite entries).
    pub fn inverse(&self) -> Transform {
        let [[a, b, c], [d, e, f]] = self.m;
        let det = a * e - b * d;
        let (ia, ib, id, ie) = (e / det, -b / det, -d / det, a / det);
        Transform {
            m: [[ia, ib, -(ia * c + ib * f)], [id, ie, -(id * c + ie * f)]],
        }
    }

    pub fn is_finite(&self) -> bool {
        self.m.iter().flatten().all(|v| v.is_finite())
    }

    /// The four corners' centres of a `w`×`h` image.
    fn corners(w: f64, h: f64) -> [(f64, f64); 4] {
        [
            (0.0, 0.0),
            (w - 1.0, 0.0),
            (0.0, h - 1.0),
            (w - 1.0, h - 1.0),
        ]
    }

    /// The largest distance between where `self` and `other` put a corner
    /// of a `w`×`h` image.
    pub fn max_corner_distance(&self, other: &Transform, w: f64, h: f64) -> f64 {
        Self::corners(w, h)
            .iter()
            .map(|&(x, y)| {
                let (a, b) = (self.apply(x, y), other.apply(x, y));
                (a.0 - b.0).hypot(a.1 - b.1)
            })
            .fold(0.0, f64::max)
    }

    /// How far the map moves a corner of a `w`×`h` image at most.
    pub fn max_corner_shift(&self, w: f64, h: f64) -> f64 {
        self.max_corner_distance(&Transform::IDENTITY, w, h)
    }

    /// Mean scale (√|det|), rotation (degrees) and the shift of the image
    /// centre (px) of a `w`×`h` image.
    pub fn decompose(&self, w: f64, h: f64) -> (f64, f64, (f64, f64)) {
        let [[a, b, _], [d, e, _]] = self.m;
        let scale = (a * e - b * d).abs().sqrt();
        let angle = (d - b).atan2(a + e).to_degrees();
        let (cx, cy) = ((w - 1.0) / 2.0, (h - 1.0) / 2.0);
        let (u, v) = self.apply(cx, cy);
        (scale, angle, (u - cx, v - cy))
    }

    /// The map between full-size pixels of the map `self` between reduced
    /// ones, the reduction averaging `factor`×`factor` blocks (reduced pixel
    /// i has its centre at full-size `factor·i + (factor − 1)/2`).
    pub fn unreduced(&self, factor: usize) -> Transform {
        let f = factor as f64;
        let o = (f - 1.0) / 2.0;
        let up = Transform {
            m: [[f, 0.0, o], [0.0, f, o]],
        };
        up.compose(self).compose(&up.inverse())
    }
}

/// How to align a stack.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AlignOptions {
    pub mode: AlignMode,
    pub model: AlignModel,
    /// The reference plane k (as the stack numbers its planes);
    /// `None` = the middle plane, N / 2.
    pub reference: Option<usize>,
    /// Whether each frame's brightness is matched to the reference plane's
    /// before stacking (`--align-exposure`, [`exposure`]).
    #[serde(default)]
    pub exposure: bool,
}

impl Default for AlignOptions {
    fn default() -> Self {
        AlignOptions {
            mode: AlignMode::Auto,
            model: AlignModel::Similarity,
            reference: None,
            exposure: false,
        }
    }
}

/// One plane's alignment (an entry of `align.json`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct PlaneAlignment {
    /// The plane k.
    pub plane: usize,
    /// Reference pixel → frame pixel.
    pub matrix: [[f64; 3]; 2],
    pub scale: f64,
    pub rotation_deg: f64,
    /// The shift of the image centre, px.
    pub translation_px: [f64; 2],
    /// The ECC correlation with its neighbour (1 for the reference).
    pub score: f64,
    pub converged: bool,
    /// Why the plane could not be aligned to its neighbour (it took the
    /// neighbour's transform); `None` when it was.
    pub failure: Option<String>,
    /// With `--align-exposure`: the brightness correction
    /// `ref ≈ gain·v + offset` (offset in 8-bit units, [`exposure`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gain: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub offset: Option<f64>,
}

/// A stack's alignment: the content of `align.json`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Alignment {
    pub model: AlignModel,
    /// The reference plane k.
    pub reference: usize,
    pub width: u32,
    pub height: u32,
    /// The reduction of the planes the estimation ran on (1 = full size).
    pub reduction: usize,
    /// Entries in plane order k = 0 … N−1.
    pub planes: Vec<PlaneAlignment>,
    /// The largest corner shift of any plane, px.
    pub max_corner_shift_px: f64,
    /// The same with every neighbour pair that moves a corner less than
    /// [`PAIR_DEADBAND_PX`], or whose move is not [`ecc::significant`],
    /// taken as still: what `auto` decides on.
    pub auto_shift_px: f64,
    /// The rectangle every plane covers `[x, y, width, height]`.
    pub common_rect: [u32; 4],
}

impl Alignment {
    /// The transform of plane k.
    pub fn transform(&self, plane: usize) -> Transform {
        Transform {
            m: self.planes[plane].matrix,
        }
    }

    /// Plane k's exposure correction, if one was estimated.
    pub fn exposure(&self, plane: usize) -> Option<exposure::Exposure> {
        let p = self.planes.get(plane)?;
        Some(exposure::Exposure {
            gain: p.gain?,
            offset: p.offset?,
        })
    }

    /// Records every plane's exposure, `exposures[k]` for plane k.
    pub fn set_exposures(&mut self, exposures: &[exposure::Exposure]) {
        for (p, e) in self.planes.iter_mut().zip(exposures) {
            p.gain = Some(e.gain);
            p.offset = Some(e.offset);
        }
    }

    /// Every plane still (identity), as `auto` records a stack it could not
    /// align.
    pub fn still(width: u32, height: u32, n: usize, plane_of: &dyn Fn(usize) -> usize) -> Self {
        let mut planes: Vec<PlaneAlignment> = (0..n)
            .map(|i| PlaneAlignment {
                plane: plane_of(i),
                matrix: Transform::IDENTITY.m,
                scale: 1.0,
                rotation_deg: 0.0,
                translation_px: [0.0, 0.0],
                score: 0.0,
                converged: false,
                failure: Some("not aligned".into()),
                gain: None,
                offset: None,
            })
            .collect();
        planes.sort_by_key(|p| p.plane);
        Alignment {
            model: AlignModel::Similarity,
            reference: n / 2,
            width,
            height,
            reduction: 1,
            planes,
            max_corner_shift_px: 0.0,
            auto_shift_px: 0.0,
            common_rect: [0, 0, width, height],
        }
    }

    /// Whether `auto` warps: some plane moves a corner by
    /// [`AUTO_THRESHOLD_PX`] or more (pairs below [`PAIR_DEADBAND_PX`] taken
    /// as still).
    pub fn moves(&self) -> bool {
        self.auto_shift_px >= AUTO_THRESHOLD_PX
    }
}

/// The reduction factor that brings the long side to at most [`MAX_SIDE`].
pub fn reduction_for(width: u32, height: u32) -> usize {
    (width.max(height) as usize).div_ceil(MAX_SIDE).max(1)
}

/// The reduction factor of `auto`'s quick look ([`QUICK_SIDE`]): a
/// multiple of [`reduction_for`]'s, so that the quick planes can be made
/// from the estimation's ([`Gray::block_reduced`]).
pub fn quick_reduction_for(width: u32, height: u32) -> usize {
    let r = reduction_for(width, height);
    let reduced_long = width.max(height) as usize / r;
    r * reduced_long.div_ceil(QUICK_SIDE).max(1)
}

/// The quick look of one neighbour pair (see [`quick_pair_shift`]): the
/// corner shift in full-size px, 0 when not significant, infinite when it
/// could not be estimated.
pub fn quick_shift_of(
    a: &Gray,
    b: &Gray,
    reduction: usize,
    width: u32,
    height: u32,
    model: AlignModel,
) -> f64 {
    match ecc::quick_pair(a, b, model) {
        Ok(fit) if fit.transform.is_finite() => {
            let s = fit
                .transform
                .unreduced(reduction)
                .max_corner_shift(width as f64, height as f64);
            let moves = ecc::significant(fit.identity_score, fit.score, ecc::QUICK_SIGNIFICANCE);
            log::debug!(
                "alignment: quick look: {s:.3} px, correlation {:.5} -> {:.5}{}",
                fit.identity_score,
                fit.score,
                if moves { "" } else { " (not significant)" }
            );
            if moves {
                s
            } else {
                0.0
            }
        }
        _ => f64::INFINITY,
    }
}

/// `auto`'s quick look: each neighbour pair (push order) estimated on
/// planes reduced by `reduction` ([`quick_reduction_for`]), from the
/// identity, on one level. Returns the largest corner shift (full-size px)
/// of any pair whose transform is [`ecc::significant`] (0 for one that is
/// not), infinite if a pair could not be estimated: below
/// [`PAIR_DEADBAND_PX`] the stack does not move and needs no warp.
pub fn quick_pair_shift(
    planes: &[Gray],
    reduction: usize,
    width: u32,
    height: u32,
    model: AlignModel,
) -> f64 {
    (1..planes.len())
        .into_par_iter()
        .map(|i| quick_shift_of(&planes[i - 1], &planes[i], reduction, width, height, model))
        .reduce(|| 0.0, f64::max)
}

/// A frame's reduced grey plane for [`estimate`].
pub fn reduce(frame: &Frame, factor: usize) -> Gray {
    Gray::reduced(frame, factor)
}

/// An axis-aligned rectangle of the reference frame inside every plane's
/// footprint: each side moved in until `u ≥ 0`, `u ≤ w − 1`, `v ≥ 0` and
/// `v ≤ h − 1` hold at its two ends for every plane (the constraints are
/// linear, so the ends suffice), a few rounds since the sides depend on one
/// another. Meant for the near-identity maps of a focal stack.
fn common_rect(transforms: &[Transform], w: u32, h: u32) -> [u32; 4] {
    let (wm, hm) = (w as f64 - 1.0, h as f64 - 1.0);
    let (mut x0, mut y0, mut x1, mut y1) = (0.0f64, 0.0f64, wm, hm);
    for _ in 0..6 {
        let (mut nx0, mut ny0, mut nx1, mut ny1) = (0.0f64, 0.0f64, wm, hm);
        for t in transforms {
            let [[a, b, c], [d, e, f]] = t.m;
            if a <= 0.0 || e <= 0.0 {
                return [0, 0, 0, 0];
            }
            for y in [y0, y1] {
                nx0 = nx0.max(-(b * y + c) / a);
                nx1 = nx1.min((wm - b * y - c) / a);
            }
            for x in [x0, x1] {
                ny0 = ny0.max(-(d * x + f) / e);
                ny1 = ny1.min((hm - d * x - f) / e);
            }
        }
        (x0, y0, x1, y1) = (nx0.ceil(), ny0.ceil(), nx1.floor(), ny1.floor());
        if x0 > x1 || y0 > y1 {
            return [0, 0, 0, 0];
        }
    }
    let inside = |x: f64, y: f64| {
        transforms.iter().all(|t| {
            let (u, v) = t.apply(x, y);
            u >= -1e-9 && v >= -1e-9 && u <= wm + 1e-9 && v <= hm + 1e-9
        })
    };
    // The last round's bounds may still leave a corner a hair outside.
    while x0 < x1
        && y0 < y1
        && ![(x0, y0), (x1, y0), (x0, y1), (x1, y1)]
            .iter()
            .all(|&(x, y)| inside(x, y))
    {
        (x0, y0, x1, y1) = (x0 + 1.0, y0 + 1.0, x1 - 1.0, y1 - 1.0);
    }
    if x0 > x1 || y0 > y1 {
        return [0, 0, 0, 0];
    }
    [
        x0 as u32,
        y0 as u32,
        (x1 - x0) as u32 + 1,
        (y1 - y0) as u32 + 1,
    ]
}

/// Estimates every plane's transform to the reference plane.
///
/// `planes[i]` is the reduced grey plane ([`reduce`], factor `reduction`)
/// of the i-th frame **in push order**, and `plane_of(i)` its plane k; the
/// frames are `width`×`height`. Each frame is aligned to its neighbour in
/// push order towards the reference, and the maps are chained. More than
/// half the planes failing is an [`Error::InvalidParameter`] that suggests
/// `--align none`.
pub fn estimate(
    planes: &[Gray],
    plane_of: &dyn Fn(usize) -> usize,
    width: u32,
    height: u32,
    reduction: usize,
    options: &AlignOptions,
) -> Result<Alignment> {
    let n = planes.len();
    if n == 0 {
        return Err(Error::EmptyStack);
    }
    let k_ref = options.reference.unwrap_or(n / 2);
    if k_ref >= n {
        return Err(Error::PlaneOutOfRange {
            plane: k_ref,
            planes: n,
        });
    }
    let i_ref = (0..n)
        .find(|&i| plane_of(i) == k_ref)
        .ok_or(Error::PlaneOutOfRange {
            plane: k_ref,
            planes: n,
        })?;
    let pyramids: Vec<Pyramid> = planes.par_iter().map(|p| Pyramid::new(p.clone())).collect();
    // Frame i against its neighbour towards the reference: template = the
    // neighbour, image = frame i, so the fit maps neighbour → frame i.
    let toward = |i: usize| if i < i_ref { i + 1 } else { i - 1 };
    let fits: Vec<Option<std::result::Result<PairFit, ecc::PairFailure>>> = (0..n)
        .into_par_iter()
        .map(|i| {
            (i != i_ref).then(|| ecc::align_pair(&pyramids[toward(i)], &pyramids[i], options.model))
        })
        .collect();
    let failed = fits.iter().filter(|f| matches!(f, Some(Err(_)))).count();
    if n > 2 && 2 * failed > n - 1 || n == 2 && failed == 1 {
        let why = fits
            .iter()
            .find_map(|f| match f {
                Some(Err(e)) => Some(e.0.clone()),
                _ => None,
            })
            .unwrap_or_default();
        return Err(Error::InvalidParameter(format!(
            "alignment failed for {failed} of {} planes ({why}); stack without it with --align none",
            n - 1
        )));
    }
    let (w, h) = (width as f64, height as f64);
    // Chain outwards from the reference.
    let mut global = vec![Transform::IDENTITY; n];
    let mut still = vec![Transform::IDENTITY; n];
    let order: Vec<usize> = (i_ref + 1..n).chain((0..i_ref).rev()).collect();
    let mut entries: Vec<Option<PlaneAlignment>> = vec![None; n];
    let entry = |i: usize, t: &Transform, score: f64, converged: bool, failure: Option<String>| {
        let (scale, rotation_deg, (tx, ty)) = t.decompose(w, h);
        PlaneAlignment {
            plane: plane_of(i),
            matrix: t.m,
            scale,
            rotation_deg,
            translation_px: [tx, ty],
            score,
            converged,
            failure,
            gain: None,
            offset: None,
        }
    };
    entries[i_ref] = Some(entry(i_ref, &Transform::IDENTITY, 1.0, true, None));
    for i in order {
        let prev = global[toward(i)];
        let (pair, score, converged, failure, moves) = match &fits[i] {
            Some(Ok(fit)) if fit.transform.is_finite() => (
                fit.transform.unreduced(reduction),
                fit.score,
                fit.converged,
                None,
                // `auto` warps only for motion that a converged fit
                // explains well.
                fit.converged && ecc::significant(fit.identity_score, fit.score, ecc::SIGNIFICANCE),
            ),
            Some(Ok(_)) => (
                Transform::IDENTITY,
                0.0,
                false,
                Some("the estimate diverged".into()),
                false,
            ),
            Some(Err(e)) => (Transform::IDENTITY, 0.0, false, Some(e.0.clone()), false),
            None => unreachable!("only the reference has no fit"),
        };
        global[i] = pair.compose(&prev);
        still[i] = if !moves || pair.max_corner_shift(w, h) < PAIR_DEADBAND_PX {
            still[toward(i)]
        } else {
            pair.compose(&still[toward(i)])
        };
        entries[i] = Some(entry(i, &global[i], score, converged, failure));
    }
    let mut planes_out: Vec<PlaneAlignment> = entries
        .into_iter()
        .map(|e| e.expect("every plane"))
        .collect();
    planes_out.sort_by_key(|p| p.plane);
    let max_shift = |ts: &[Transform]| {
        ts.iter()
            .map(|t| t.max_corner_shift(w, h))
            .fold(0.0, f64::max)
    };
    let max_corner_shift_px = max_shift(&global);
    let auto_shift_px = max_shift(&still);
    Ok(Alignment {
        model: options.model,
        reference: k_ref,
        width,
        height,
        reduction,
        common_rect: common_rect(&global, width, height),
        planes: planes_out,
        max_corner_shift_px,
        auto_shift_px,
    })
}

/// The rectangle `rect` (`[x, y, width, height]`, inside) of the row-major
/// `v` of `channels` values a pixel, rows `w` pixels long; empty stays empty.
pub fn cut<T: Copy>(v: &[T], w: u32, rect: [u32; 4], channels: usize) -> Vec<T> {
    if v.is_empty() {
        return Vec::new();
    }
    let [x0, y0, cw, ch] = rect.map(|v| v as usize);
    let w = w as usize;
    (y0..y0 + ch)
        .flat_map(|y| {
            v[(y * w + x0) * channels..(y * w + x0 + cw) * channels]
                .iter()
                .copied()
        })
        .collect()
}

/// A frame cut to `rect` (inside it).
pub fn cut_frame(f: &Frame, rect: [u32; 4]) -> Result<Frame> {
    let (w, [_, _, cw, ch]) = (f.width(), rect);
    match f.pixels() {
        Pixels::Gray8(v) => Frame::gray8(cw, ch, cut(v, w, rect, 1)),
        Pixels::Gray16(v) => Frame::gray16(cw, ch, cut(v, w, rect, 1)),
        Pixels::Rgb8(v) => Frame::rgb8(cw, ch, cut(v, w, rect, 3)),
    }
}

/// The rectangle `[x, y, width, height]` of a stack's result (`--crop`):
/// every per-pixel output cut to it.
pub fn crop_result(r: &StackResult, rect: [u32; 4]) -> Result<StackResult> {
    let [x0, y0, cw, ch] = rect;
    if cw == 0 || ch == 0 || x0 + cw > r.width || y0 + ch > r.height {
        return Err(Error::InvalidParameter(format!(
            "crop rectangle {rect:?} is not inside the {}x{} result",
            r.width, r.height
        )));
    }
    let aif = cut_frame(&r.aif, rect)?;
    Ok(StackResult {
        width: cw,
        height: ch,
        aif,
        index: cut(&r.index, r.width, rect, 1),
        height_map: cut(&r.height_map, r.width, rect, 1),
        peak: cut(&r.peak, r.width, rect, 1),
        depth_um: cut(&r.depth_um, r.width, rect, 1),
        confidence: cut(&r.confidence, r.width, rect, 1),
        depth_regularized_um: cut(&r.depth_regularized_um, r.width, rect, 1),
        trusted: cut(&r.trusted, r.width, rect, 1),
        ..*r
    })
}

/// How far an estimated alignment is from the known one.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct AlignScore {
    /// RMS over planes of each plane's largest corner error, px.
    pub corner_rms_px: f64,
    /// The largest corner error of any plane, px.
    pub corner_max_px: f64,
    /// Each plane's largest corner error, plane order.
    pub per_plane_px: Vec<f64>,
}

/// Scores `a` against the true maps `truth[k]` (plane order) from a common
/// frame of the truth's to plane k: both are taken relative to `a`'s
/// reference plane, `T_k ∘ T_ref⁻¹`, so any choice of reference compares.
pub fn score(a: &Alignment, truth: &[Transform]) -> Result<AlignScore> {
    if truth.len() != a.planes.len() {
        return Err(Error::InvalidParameter(format!(
            "{} true transforms for {} aligned planes",
            truth.len(),
            a.planes.len()
        )));
    }
    let (w, h) = (a.width as f64, a.height as f64);
    let to_ref = truth[a.reference].inverse();
    let per_plane_px: Vec<f64> = (0..truth.len())
        .map(|k| {
            a.transform(k)
                .max_corner_distance(&truth[k].compose(&to_ref), w, h)
        })
        .collect();
    let n = per_plane_px.len().max(1) as f64;
    Ok(AlignScore {
        corner_rms_px: (per_plane_px.iter().map(|e| e * e).sum::<f64>() / n).sqrt(),
        corner_max_px: per_plane_px.iter().copied().fold(0.0, f64::max),
        per_plane_px,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn compose_inverse_and_unreduce_agree_with_points() {
        let a = Transform::similarity(1.03, 0.02, 4.0, -2.0);
        let b = Transform::about(0.98, -0.01, (1.5, 0.5), (50.0, 40.0));
        let (x, y) = (17.0, 33.0);
        let ab = a.compose(&b).apply(x, y);
        let (bx, by) = b.apply(x, y);
        let want = a.apply(bx, by);
        assert!((ab.0 - want.0).abs() < 1e-9 && (ab.1 - want.1).abs() < 1e-9);
        let back = a.inverse().compose(&a);
        assert!(back.max_corner_distance(&Transform::IDENTITY, 100.0, 100.0) < 1e-9);
        // A shift of 1 reduced px at factor 4 is 4 full-size px.
        let t = Transform::translation(1.0, 0.0).unreduced(4);
        assert!(t.max_corner_distance(&Transform::translation(4.0, 0.0), 100.0, 100.0) < 1e-9);
        let (s, r, (tx, ty)) = b.decompose(101.0, 81.0);
        assert!((s - 0.98).abs() < 1e-9 && (r - (-0.01f64).to_degrees()).abs() < 1e-9);
        assert!((tx - 1.5).abs() < 1e-9 && (ty - 0.5).abs() < 1e-9);
    }

    #[test]
    fn common_rect_is_inside_every_plane() {
        let ts = [
            Transform::IDENTITY,
            Transform::translation(5.0, -3.0),
            Transform::about(1.02, 0.0, (0.0, 0.0), (49.5, 49.5)),
        ];
        let [x, y, w, h] = common_rect(&ts, 100, 100);
        assert!(w > 80 && h > 80, "{x} {y} {w} {h}");
        for t in &ts {
            for (cx, cy) in [(x, y), (x + w - 1, y + h - 1)] {
                let (u, v) = t.apply(cx as f64, cy as f64);
                assert!(u >= 0.0 && v >= 0.0 && u <= 99.0 && v <= 99.0);
            }
        }
    }
}
