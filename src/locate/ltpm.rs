//! Paper B §3.1: Line-Type Pattern Matching. Finger tips in 2D from the
//! lines of the AIF image, z from the HEIGHT image along the inner lines.

use super::{not_found, Geometry, Tip};
use crate::error::Result;
use crate::stack::StackResult;

/// Options of LTPM.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LtpmParams {
    /// Pixels along the tip end of an inner line used for the HEIGHT fit
    /// (80 in paper B §3.1.4).
    pub fit_px: usize,
}

impl Default for LtpmParams {
    fn default() -> Self {
        LtpmParams { fit_px: 80 }
    }
}

/// The finger tips of one sweep (paper B's layout: two fingers, tips up),
/// named `left` and `right`; [`crate::Error::NotFound`] when neither is.
pub fn locate_fingers(
    result: &StackResult,
    geom: &Geometry,
    params: &LtpmParams,
) -> Result<Vec<Tip>> {
    let _ = (result, geom, params);
    Err(not_found("LTPM: not implemented yet"))
}
