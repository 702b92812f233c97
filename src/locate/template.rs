//! Paper A §V.A: tip detection by template matching during calibration.
//!
//! 1. A template of the glass tip is taken once, before calibration
//!    ([`TipTemplate::capture`]).
//! 2. The focal images of a sweep are acquired.
//! 3. The template is matched in each image by normalised cross-correlation;
//!    the image with the largest correlation gives (X, Y) and a temporary Z.
//! 4. The partial images centred on (X, Y) are cut from every focal image;
//! 5. their partial-image IQM gives Z ([`super::zfocus`]).
//!
//! Matching all of every 512² focal image would cost a full-image NCC per
//! plane; instead the template is first matched over the whole AIF image
//! (all in focus, so it matches best there), and each focal image is then
//! searched only within `search_margin_px` of that placement. Step 3's
//! result is the same whenever the tip lies within the margin of its AIF
//! position in every image, which holds for a static tip (the sweep takes a
//! few tens of ms).

use super::zfocus::focus_curve;
use super::{not_found, Geometry, Layout, Method, Tip};
use crate::error::{Error, Result};
use crate::focus::FocusParams;
use crate::frame::Frame;
use crate::vision::{self, GrayImage, Rect};

/// Options of the template method.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TemplateParams {
    /// Half side of the template, pixels (the template is `2h+1` square).
    pub half_size_px: u32,
    /// How far from the AIF match each focal image is searched, pixels.
    pub search_margin_px: u32,
    /// Lowest NCC score accepted as the tip.
    pub min_score: f32,
    /// Half side of the partial image for z, pixels.
    pub window_half_px: u32,
    /// IQM of the partial images (paper A: a 5×5 area).
    pub focus: FocusParams,
    /// Where to match in the AIF image (the whole image when `None`).
    pub search: Option<Rect>,
    /// How the glass enters the image: its axis from the tip toward the base
    /// is +x (horizontal, paper A) or +y (vertical).
    pub layout: Layout,
    /// Refines the matched tip along that axis by up to this many pixels
    /// ([`super::refine::refine_tip`]; 0: the NCC placement as paper A). A
    /// needle looks alike along its own axis, so NCC places its tip worst
    /// there; the end of the glass's dark pixels pins it.
    pub refine_tip_px: f64,
    /// Then places the tip along the axis by the edge spread of the glass's
    /// darkening summed across a strip this many pixels either side of the
    /// axis ([`super::refine::tip_edge_spread`], searched within
    /// `refine_tip_px`; 0: off). The last dark pixel of a glass narrower
    /// than a pixel moves with the glass's sub-pixel position across its
    /// axis; the summed darkening does not.
    #[serde(default = "default_edge_spread_half_px")]
    pub edge_spread_half_px: u32,
}

/// The unit axis from the tip toward the glass's base.
fn axis(layout: Layout) -> [f64; 2] {
    match layout {
        Layout::Horizontal => [1.0, 0.0],
        Layout::Vertical => [0.0, 1.0],
    }
}

/// How far off the glass's axis [`tip_edge_spread`](super::refine::tip_edge_spread)
/// looks for it after the template's placement, pixels.
const EDGE_SPREAD_ACROSS_PX: u32 = 3;

/// How far from the given tip [`TipTemplate::capture`] looks for the glass's
/// tip, pixels (across the axis; along it `refine_tip_px` more).
const CAPTURE_SEARCH_PX: f64 = 10.0;

fn default_edge_spread_half_px() -> u32 {
    7
}

impl Default for TemplateParams {
    fn default() -> Self {
        TemplateParams {
            half_size_px: 16,
            search_margin_px: 6,
            min_score: 0.5,
            window_half_px: 8,
            focus: FocusParams::PAPER,
            search: None,
            layout: Layout::Horizontal,
            refine_tip_px: 6.0,
            edge_spread_half_px: default_edge_spread_half_px(),
        }
    }
}

/// A tip template cut from an image around a known tip.
#[derive(Debug, Clone)]
pub struct TipTemplate {
    pub name: String,
    pub image: GrayImage,
    /// Where the tip lies inside the template, pixels.
    pub tip_offset_px: [f64; 2],
}

impl TipTemplate {
    /// Cuts the template around `tip_px` of `image` (an AIF image), clipped
    /// to the image; the tip need not be at its centre near a border.
    pub fn capture(
        name: &str,
        image: &Frame,
        tip_px: [f64; 2],
        params: &TemplateParams,
    ) -> Result<TipTemplate> {
        let gray = vision::to_gray8(image);
        let (w, h) = (gray.width() as i64, gray.height() as i64);
        let half = params.half_size_px as i64;
        if half < 2 || 2 * half + 1 > w.min(h) {
            return Err(Error::InvalidParameter(format!(
                "template half size {half} px does not fit a {w}x{h} image (2..)"
            )));
        }
        if !(tip_px[0] >= 0.0 && tip_px[1] >= 0.0 && tip_px[0] < w as f64 && tip_px[1] < h as f64) {
            return Err(Error::InvalidParameter(format!(
                "template: tip {tip_px:?} lies outside the {w}x{h} image"
            )));
        }
        // The tip given may be a few pixels off (a guess from another sweep,
        // the glass moved since): the template's tip is placed where this
        // image shows it.
        let tip_px = if params.refine_tip_px > 0.0 && params.edge_spread_half_px > 0 {
            super::refine::tip_edge_spread(
                &gray,
                tip_px,
                axis(params.layout),
                params.refine_tip_px + CAPTURE_SEARCH_PX,
                params.edge_spread_half_px,
                CAPTURE_SEARCH_PX as u32,
            )
            .map_or(tip_px, |e| e.tip_px)
        } else {
            tip_px
        };
        let side = 2 * half + 1;
        let x0 = (tip_px[0].round() as i64 - half).clamp(0, w - side);
        let y0 = (tip_px[1].round() as i64 - half).clamp(0, h - side);
        let cut = image::imageops::crop_imm(&gray, x0 as u32, y0 as u32, side as u32, side as u32)
            .to_image();
        Ok(TipTemplate {
            name: name.to_string(),
            image: cut,
            tip_offset_px: [tip_px[0] - x0 as f64, tip_px[1] - y0 as f64],
        })
    }
}

/// Locates the template's tip in a sweep (`frames` in plane order, `aif`
/// their AIF image).
pub fn locate_with_template(
    template: &TipTemplate,
    aif: &Frame,
    frames: &[Frame],
    geom: &Geometry,
    params: &TemplateParams,
) -> Result<Tip> {
    geom.validate()?;
    if frames.is_empty() {
        return Err(Error::EmptyStack);
    }
    let gray = vision::to_gray8(aif);
    let coarse = vision::best_match(&vision::match_template_ncc(
        &gray,
        &template.image,
        params.search,
    )?)
    .ok_or_else(|| not_found("template: no placement in the AIF image"))?;
    if coarse.score < params.min_score {
        return Err(not_found(format!(
            "template: best NCC {:.2} in the AIF image is below {:.2}: tip not in view",
            coarse.score, params.min_score
        )));
    }
    let (tw, th) = (template.image.width(), template.image.height());
    let m = params.search_margin_px;
    let window = Rect::new(
        coarse.x.saturating_sub(m),
        coarse.y.saturating_sub(m),
        tw + 2 * m,
        th + 2 * m,
    );
    // Step 3: the focal image with the best correlation.
    let best = {
        use rayon::prelude::*;
        frames
            .par_iter()
            .enumerate()
            .map(|(k, f)| {
                let map = vision::match_template_ncc(
                    &vision::to_gray8(f),
                    &template.image,
                    Some(window),
                )?;
                Ok((k, vision::best_match(&map)))
            })
            .collect::<Result<Vec<_>>>()?
    };
    let (_, m) = best
        .into_iter()
        .filter_map(|(k, m)| m.map(|m| (k, m)))
        .max_by(|a, b| a.1.score.total_cmp(&b.1.score).then(b.0.cmp(&a.0)))
        .ok_or_else(|| not_found("template: no placement in the focal images"))?;
    let mut tip_px = m.locate(template.tip_offset_px[0], template.tip_offset_px[1]);
    if params.refine_tip_px > 0.0 {
        let u = axis(params.layout);
        let inside = [tip_px[0] + 3.0 * u[0], tip_px[1] + 3.0 * u[1]];
        tip_px = super::refine::refine_tip(&gray, inside, u, params.refine_tip_px + 3.0);
        if params.edge_spread_half_px > 0 {
            if let Some(e) = super::refine::tip_edge_spread(
                &gray,
                tip_px,
                u,
                params.refine_tip_px,
                params.edge_spread_half_px,
                EDGE_SPREAD_ACROSS_PX,
            ) {
                tip_px = e.tip_px;
            }
        }
    }
    // Steps 4–5: Z from the partial images at (X, Y).
    let curve = focus_curve(frames, tip_px, params.window_half_px, &params.focus, geom)?;
    let xy = geom.px_to_um(tip_px);
    Ok(Tip {
        name: template.name.clone(),
        tip_um: [xy[0], xy[1], curve.z_um],
        tip_px,
        inclination_deg: None,
        method: Method::Template,
        confidence: (m.score as f64).clamp(0.0, 1.0),
    })
}
