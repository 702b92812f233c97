//! Paper A §IV.A: needle tips from the silhouettes in the AIF image, z from
//! the partial-image total IQM across the focal stack (§III.D).
//!
//! 1. The AIF image (built by the caller from the sweep).
//! 2. Binarisation (Otsu: the needles are darker than the background),
//!    erosion then dilation to remove noise; then a closing (dilation,
//!    erosion) that joins the two dark borders of a needle across its bright
//!    middle band into one silhouette.
//! 3. Labelling: the two largest components that enter from the image's
//!    right border are the needles.
//! 4. The tip (X, Y) is the left end of each silhouette (paper A's layout:
//!    tips at the left, condition (2)).
//! 5. Z by the partial-image IQM of [`super::zfocus`] around the tip.
//!
//! The needle named `upper` is the one with the larger z, `lower` the other
//! (paper A: the upper glass lies 100–200 µm above the lower one).
//!
//! Background subtraction (§IV.B): [`locate_moving_needle`] removes the
//! silhouette of the needle that did not move (the background image's
//! component that overlaps the current silhouette best) and keeps the other.
//!
//! This is paper A's layout. On paper B's (fingers from the bottom, tips
//! up) no silhouette enters from the right and the method reports
//! [`crate::Error::NotFound`]; use LTPM there.

use super::zfocus::focus_curve;
use super::{not_found, Geometry, Method, Tip};
use crate::error::{Error, Result};
use crate::focus::FocusParams;
use crate::frame::Frame;
use crate::vision::{self, Components, Connectivity, GrayImage, Polarity, Region};

/// Options of the silhouette method.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SilhouetteParams {
    /// Radius of the erosion and dilation that remove noise, pixels.
    pub open_radius: u8,
    /// Radius of the closing that fills a needle's bright middle band.
    pub close_radius: u8,
    /// Smallest silhouette kept, pixels.
    pub min_area_px: u64,
    /// Half side of the partial image for z, pixels.
    pub window_half_px: u32,
    /// IQM of the partial images (paper A: a 5×5 area).
    pub focus: FocusParams,
    /// How far past the silhouette's left end the tip may be found along
    /// the needle's axis, pixels (0: the left end itself, as paper A).
    pub refine_tip_px: f64,
}

impl Default for SilhouetteParams {
    fn default() -> Self {
        SilhouetteParams {
            open_radius: 1,
            close_radius: 12,
            min_area_px: 200,
            window_half_px: 8,
            focus: FocusParams::PAPER,
            refine_tip_px: 40.0,
        }
    }
}

/// The binary silhouette image of an AIF image (steps 2–3 before labelling).
pub fn silhouettes(aif: &Frame, params: &SilhouetteParams) -> GrayImage {
    let gray = vision::to_gray8(aif);
    let level = vision::otsu_level(&gray);
    let bin = vision::binarize(&gray, level, Polarity::Dark);
    let opened = vision::dilate(&vision::erode(&bin, params.open_radius), params.open_radius);
    vision::erode(
        &vision::dilate(&opened, params.close_radius),
        params.close_radius,
    )
}

/// The left end of a silhouette, subpixel: the mean row of its pixels in the
/// leftmost column.
fn left_end(comp: &Components, r: &Region) -> [f64; 2] {
    let x = r.bbox[0];
    let (mut sum, mut n) = (0.0, 0.0);
    for y in r.bbox[1]..=r.bbox[3] {
        if comp.label_at(x, y) == r.label {
            sum += y as f64;
            n += 1.0;
        }
    }
    [
        x as f64,
        if n > 0.0 {
            sum / n
        } else {
            r.leftmost[1] as f64
        },
    ]
}

/// Unit vector from the tip toward the base: the principal axis of the
/// silhouette's pixels within 40 columns of its left end, pointing right.
fn axis_of(comp: &Components, r: &Region) -> [f64; 2] {
    let x1 = (r.bbox[0] + 40).min(r.bbox[2]);
    let mut pts = Vec::new();
    for y in r.bbox[1]..=r.bbox[3] {
        for x in r.bbox[0]..=x1 {
            if comp.label_at(x, y) == r.label {
                pts.push([x as f64, y as f64]);
            }
        }
    }
    match vision::fit_line(&pts) {
        Some(f) if f.direction[0] < 0.0 => [-f.direction[0], -f.direction[1]],
        Some(f) => f.direction,
        None => [1.0, 0.0],
    }
}

fn needle_regions(comp: &Components, params: &SilhouetteParams) -> Vec<Region> {
    let mut regions: Vec<Region> = comp
        .regions
        .iter()
        .filter(|r| r.area >= params.min_area_px && r.bbox[2] + 1 >= comp.width)
        .cloned()
        .collect();
    regions.sort_by_key(|r| std::cmp::Reverse(r.area));
    regions
}

/// The silhouette's left end, refined along the needle's axis past what
/// the erosion cut off (the tip is thinner than the structuring element).
fn needle_tip(aif: &Frame, comp: &Components, r: &Region, params: &SilhouetteParams) -> [f64; 2] {
    let start = left_end(comp, r);
    if params.refine_tip_px > 0.0 {
        super::ltpm::refine_tip(
            &vision::to_gray8(aif),
            start,
            axis_of(comp, r),
            params.refine_tip_px,
        )
    } else {
        start
    }
}

fn tip_of(
    name: &str,
    tip_px: [f64; 2],
    frames: &[Frame],
    geom: &Geometry,
    params: &SilhouetteParams,
) -> Result<Tip> {
    let curve = focus_curve(frames, tip_px, params.window_half_px, &params.focus, geom)?;
    let xy = geom.px_to_um(tip_px);
    Ok(Tip {
        name: name.to_string(),
        tip_um: [xy[0], xy[1], curve.z_um],
        tip_px,
        inclination_deg: None,
        method: Method::Silhouette,
        confidence: curve.confidence,
    })
}

fn check(aif: &Frame, frames: &[Frame], geom: &Geometry) -> Result<()> {
    geom.validate()?;
    if frames.is_empty() {
        return Err(Error::EmptyStack);
    }
    let f = &frames[0];
    if (f.width(), f.height()) != (aif.width(), aif.height()) {
        return Err(Error::SizeMismatch {
            want_w: aif.width(),
            want_h: aif.height(),
            got_w: f.width(),
            got_h: f.height(),
        });
    }
    Ok(())
}

/// Both needle tips, `upper` first then `lower` (paper A's layout: needles
/// enter from the right, tips at the left end of each silhouette). `frames`
/// are the sweep's focal images in plane order (frame k at `k·d`).
pub fn locate_needles(
    aif: &Frame,
    frames: &[Frame],
    geom: &Geometry,
    params: &SilhouetteParams,
) -> Result<Vec<Tip>> {
    check(aif, frames, geom)?;
    let comp = vision::label_components(&silhouettes(aif, params), Connectivity::Eight);
    let regions = needle_regions(&comp, params);
    if regions.len() < 2 {
        return Err(not_found(format!(
            "silhouette method: {} needle silhouette(s) entering from the right, two needed",
            regions.len()
        )));
    }
    let mut tips = regions[..2]
        .iter()
        .map(|r| {
            tip_of(
                "needle",
                needle_tip(aif, &comp, r, params),
                frames,
                geom,
                params,
            )
        })
        .collect::<Result<Vec<Tip>>>()?;
    tips.sort_by(|a, b| b.tip_um[2].total_cmp(&a.tip_um[2]));
    tips[0].name = "upper".into();
    tips[1].name = "lower".into();
    Ok(tips)
}

/// The tip of the needle that moved since `background` (the AIF image of
/// an earlier state, e.g. before a FAM piezo was driven): the background's
/// silhouette that overlaps the current ones best is the needle that stayed,
/// and is subtracted (paper A §IV.B); the largest remaining silhouette is the
/// moving needle. Named `moving`.
pub fn locate_moving_needle(
    aif: &Frame,
    background: &Frame,
    frames: &[Frame],
    geom: &Geometry,
    params: &SilhouetteParams,
) -> Result<Tip> {
    check(aif, frames, geom)?;
    if (background.width(), background.height()) != (aif.width(), aif.height()) {
        return Err(Error::SizeMismatch {
            want_w: aif.width(),
            want_h: aif.height(),
            got_w: background.width(),
            got_h: background.height(),
        });
    }
    let now = silhouettes(aif, params);
    let before = silhouettes(background, params);
    let bcomp = vision::label_components(&before, Connectivity::Eight);
    let bregions = needle_regions(&bcomp, params);
    // Intersection over union of each background needle with the current
    // silhouettes: the still needle is unchanged (≈ 1).
    let iou = |r: &Region| {
        let (mut inter, mut union) = (0u64, 0u64);
        for y in r.bbox[1]..=r.bbox[3] {
            for x in r.bbox[0]..=r.bbox[2] {
                let a = bcomp.label_at(x, y) == r.label;
                let b = now.get_pixel(x, y).0[0] != 0;
                inter += (a && b) as u64;
                union += (a || b) as u64;
            }
        }
        inter as f64 / union.max(1) as f64
    };
    let still = bregions
        .iter()
        .map(|r| (iou(r), r))
        .max_by(|a, b| a.0.total_cmp(&b.0))
        .map(|(_, r)| r)
        .ok_or_else(|| not_found("background subtraction: no needle in the background image"))?;
    // Remove the still needle (grown a little against edge noise).
    let mut mask = GrayImage::new(aif.width(), aif.height());
    for y in still.bbox[1]..=still.bbox[3] {
        for x in still.bbox[0]..=still.bbox[2] {
            if bcomp.label_at(x, y) == still.label {
                mask.put_pixel(x, y, image::Luma([255]));
            }
        }
    }
    let mask = vision::dilate(&mask, 2);
    let mut moving = now;
    for (p, m) in moving.pixels_mut().zip(mask.pixels()) {
        if m.0[0] != 0 {
            p.0[0] = 0;
        }
    }
    let comp = vision::label_components(&moving, Connectivity::Eight);
    let r = needle_regions(&comp, params)
        .into_iter()
        .next()
        .ok_or_else(|| not_found("background subtraction: no moving needle left"))?;
    tip_of(
        "moving",
        needle_tip(aif, &comp, &r, params),
        frames,
        geom,
        params,
    )
}
