//! Paper A §V.A: a tip template taken once; per focal image the NCC maximum
//! gives (X, Y) and a temporary Z, then the partial-image IQM gives Z.

use super::{not_found, Geometry, Tip};
use crate::error::Result;
use crate::frame::Frame;

/// Options of the template method.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TemplateParams {
    /// Half side of the template, pixels (the template is `2h+1` square).
    pub half_size_px: u32,
}

impl Default for TemplateParams {
    fn default() -> Self {
        TemplateParams { half_size_px: 16 }
    }
}

/// A tip template cut from an image around a known tip.
#[derive(Debug, Clone)]
pub struct TipTemplate {
    pub name: String,
    pub image: Frame,
    /// Where the tip lies inside the template, pixels.
    pub tip_offset_px: [f64; 2],
}

impl TipTemplate {
    /// Cuts the template around `tip_px` of `image` (an AIF or in-focus frame).
    pub fn capture(
        name: &str,
        image: &Frame,
        tip_px: [f64; 2],
        params: &TemplateParams,
    ) -> Result<TipTemplate> {
        let _ = (name, image, tip_px, params);
        Err(not_found("template method: not implemented yet"))
    }
}

/// Locates the template's tip in a sweep (`frames` in plane order).
pub fn locate_with_template(
    template: &TipTemplate,
    frames: &[Frame],
    geom: &Geometry,
    params: &TemplateParams,
) -> Result<Tip> {
    let _ = (template, frames, geom, params);
    Err(not_found("template method: not implemented yet"))
}
