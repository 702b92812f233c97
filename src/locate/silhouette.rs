//! Paper A §III.D: needle tips from the silhouettes in the AIF image, z from
//! the partial-image total IQM across the focal stack.

use super::{not_found, Geometry, Tip};
use crate::error::Result;
use crate::frame::Frame;

/// Options of the silhouette method.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SilhouetteParams {}

impl Default for SilhouetteParams {
    fn default() -> Self {
        SilhouetteParams {}
    }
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
    let _ = (aif, frames, geom, params);
    Err(not_found("silhouette method: not implemented yet"))
}

/// The tip of the one needle that differs from `background` (an AIF image of
/// the scene without it, or with it elsewhere): background subtraction
/// isolates the needle that moves (paper A §IV.B).
pub fn locate_moving_needle(
    aif: &Frame,
    background: &Frame,
    frames: &[Frame],
    geom: &Geometry,
    params: &SilhouetteParams,
) -> Result<Tip> {
    let _ = (aif, background, frames, geom, params);
    Err(not_found("silhouette method: not implemented yet"))
}
