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
//!    tips at the left, condition (2)), refined along the needle's axis past
//!    what the erosion cut off ([`super::refine::refine_tip`]).
//! 5. Z by the partial-image IQM of [`super::zfocus`] around the tip.
//!
//! The needle named `upper` is the one with the larger z, `lower` the other
//! (paper A: the upper glass lies 100–200 µm above the lower one).
//!
//! Background subtraction (§IV.B): [`locate_moving_needle`] removes the
//! silhouette of the needle that did not move (the background image's
//! component that overlaps the current silhouette best) and keeps the other.
//!
//! [`Layout::Vertical`] runs the same steps on paper B's layout (fingers
//! from the bottom, tips up: the top end of each silhouette, named `left`
//! and `right`), so the methods can be compared on one scene. With the
//! wrong layout no silhouette enters from the expected border and the
//! method reports [`crate::Error::NotFound`].

use super::zfocus::focus_curve;
use super::{not_found, Geometry, Layout, Method, Tip};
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
    /// How the glass enters the image (paper A: horizontal).
    pub layout: Layout,
    /// How far past the silhouette's tip end the tip may be found along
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
            layout: Layout::Horizontal,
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

/// One branch of a silhouette: where it starts (its tip end) and the
/// centres of its first cross-sections.
#[derive(Debug, Clone)]
struct Branch {
    /// Mean position of its first cross-section (the tip end), px.
    start: [f64; 2],
    /// Centres of its cross-sections, tip first, px.
    centres: Vec<[f64; 2]>,
}

/// The branches of a silhouette, swept from its tip side (columns from the
/// left in the horizontal layout, rows from the top in the vertical): a run
/// of the silhouette's pixels that touches no run of the previous
/// cross-section starts a branch, and runs that touch continue the first
/// branch they touch. One needle is one branch; two needles whose
/// silhouettes touch near the image border (paper A assumes the glass does
/// not cross, but they may come close at their bases) are two branches of
/// one silhouette, each with its own tip end. Returns the branches, longest
/// first.
fn branches(comp: &Components, r: &Region, layout: Layout) -> Vec<Branch> {
    let horizontal = layout == Layout::Horizontal;
    let (t0, t1, a0, a1) = if horizontal {
        (r.bbox[0], r.bbox[2], r.bbox[1], r.bbox[3])
    } else {
        (r.bbox[1], r.bbox[3], r.bbox[0], r.bbox[2])
    };
    let inside = |t: u32, a: u32| {
        let (x, y) = if horizontal { (t, a) } else { (a, t) };
        comp.label_at(x, y) == r.label
    };
    let point = |t: f64, a: f64| if horizontal { [t, a] } else { [a, t] };
    let mut out: Vec<Branch> = Vec::new();
    // Runs of the previous cross-section: (from, to, branch).
    let mut prev: Vec<(u32, u32, usize)> = Vec::new();
    for t in t0..=t1 {
        let mut runs = Vec::new();
        let mut a = a0;
        while a <= a1 {
            if inside(t, a) {
                let from = a;
                while a <= a1 && inside(t, a) {
                    a += 1;
                }
                runs.push((from, a - 1));
            } else {
                a += 1;
            }
        }
        let mut next = Vec::with_capacity(runs.len());
        for (from, to) in runs {
            let touching = prev
                .iter()
                .find(|&&(pf, pt, _)| from <= pt + 1 && pf <= to + 1)
                .map(|&(_, _, b)| b);
            let b = touching.unwrap_or_else(|| {
                out.push(Branch {
                    start: point(t as f64, (from + to) as f64 / 2.0),
                    centres: Vec::new(),
                });
                out.len() - 1
            });
            next.push((from, to, b));
        }
        // One centre per branch and cross-section: the middle of its runs
        // (a needle's two dark borders may not have closed into one run).
        let mut seen = Vec::new();
        for &(_, _, b) in &next {
            if seen.contains(&b) {
                continue;
            }
            seen.push(b);
            let (lo, hi) = next
                .iter()
                .filter(|r| r.2 == b)
                .fold((u32::MAX, 0), |(lo, hi), r| (lo.min(r.0), hi.max(r.1)));
            if out[b].centres.len() < 40 {
                out[b].centres.push(point(t as f64, (lo + hi) as f64 / 2.0));
            }
        }
        prev = next;
    }
    out.sort_by_key(|b| std::cmp::Reverse(b.centres.len()));
    out
}

/// Unit vector from the tip toward the base: the line through a branch's
/// first cross-section centres, pointing right (horizontal layout) or down
/// (vertical).
fn axis_of(branch: &Branch, layout: Layout) -> [f64; 2] {
    let d = vision::fit_line(&branch.centres).map(|f| f.direction);
    match (layout, d) {
        (Layout::Horizontal, Some(d)) if d[0] < 0.0 => [-d[0], -d[1]],
        (Layout::Vertical, Some(d)) if d[1] < 0.0 => [-d[0], -d[1]],
        (_, Some(d)) => d,
        (Layout::Horizontal, None) => [1.0, 0.0],
        (Layout::Vertical, None) => [0.0, 1.0],
    }
}

/// The needle branches of the silhouettes that enter from the expected
/// border, longest first; branches shorter than 20 cross-sections (noise,
/// a ragged edge) are not needles.
fn needle_branches(comp: &Components, params: &SilhouetteParams) -> Vec<Branch> {
    let mut all: Vec<Branch> = needle_regions(comp, params)
        .iter()
        .flat_map(|r| branches(comp, r, params.layout))
        .filter(|b| b.centres.len() >= 20)
        .collect();
    all.sort_by_key(|b| std::cmp::Reverse(b.centres.len()));
    all
}

/// The silhouettes that enter from the image's right border (horizontal
/// layout) or bottom border (vertical), largest first.
fn needle_regions(comp: &Components, params: &SilhouetteParams) -> Vec<Region> {
    let enters = |r: &Region| match params.layout {
        Layout::Horizontal => r.bbox[2] + 1 >= comp.width,
        Layout::Vertical => r.bbox[3] + 1 >= comp.height,
    };
    let mut regions: Vec<Region> = comp
        .regions
        .iter()
        .filter(|r| r.area >= params.min_area_px && enters(r))
        .cloned()
        .collect();
    regions.sort_by_key(|r| std::cmp::Reverse(r.area));
    regions
}

/// A branch's tip end, refined along the needle's axis past what the
/// erosion cut off (the tip is thinner than the structuring element).
fn needle_tip(aif: &Frame, branch: &Branch, params: &SilhouetteParams) -> [f64; 2] {
    if params.refine_tip_px > 0.0 {
        super::refine::refine_tip(
            &vision::to_gray8(aif),
            branch.start,
            axis_of(branch, params.layout),
            params.refine_tip_px,
        )
    } else {
        branch.start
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
    let found = needle_branches(&comp, params);
    if found.len() < 2 {
        return Err(not_found(format!(
            "silhouette method: {} needle(s) entering from the {} border, two needed",
            found.len(),
            match params.layout {
                Layout::Horizontal => "right",
                Layout::Vertical => "bottom",
            }
        )));
    }
    let mut tips = found[..2]
        .iter()
        .map(|b| tip_of("needle", needle_tip(aif, b, params), frames, geom, params))
        .collect::<Result<Vec<Tip>>>()?;
    match params.layout {
        Layout::Horizontal => {
            tips.sort_by(|a, b| b.tip_um[2].total_cmp(&a.tip_um[2]));
            tips[0].name = "upper".into();
            tips[1].name = "lower".into();
        }
        Layout::Vertical => {
            tips.sort_by(|a, b| a.tip_um[0].total_cmp(&b.tip_um[0]));
            tips[0].name = "left".into();
            tips[1].name = "right".into();
        }
    }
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
    let b = needle_branches(&comp, params)
        .into_iter()
        .next()
        .ok_or_else(|| not_found("background subtraction: no moving needle left"))?;
    tip_of("moving", needle_tip(aif, &b, params), frames, geom, params)
}
