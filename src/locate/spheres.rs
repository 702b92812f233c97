//! Paper B §3.2: microspheres by Hough gradient circles on the AIF image and
//! Contour-Depth Averaging (Eq. 4) over HEIGHT.

use super::{not_found, Geometry, SphereFound};
use crate::error::Result;
use crate::stack::StackResult;

/// Options of the sphere search.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SphereParams {
    pub min_diameter_um: f64,
    pub max_diameter_um: f64,
}

impl Default for SphereParams {
    fn default() -> Self {
        SphereParams {
            min_diameter_um: 8.0,
            max_diameter_um: 120.0,
        }
    }
}

/// The microspheres of one sweep, the most confident first;
/// [`crate::Error::NotFound`] when there is none.
pub fn locate_spheres(
    result: &StackResult,
    geom: &Geometry,
    params: &SphereParams,
) -> Result<Vec<SphereFound>> {
    let _ = (result, geom, params);
    Err(not_found("spheres: not implemented yet"))
}
