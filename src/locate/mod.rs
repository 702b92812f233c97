//! 3D positions of finger tips, needles, pipettes and microspheres from a
//! sweep's AIF and HEIGHT images and its focal stack (paper A §III.D, §V.A;
//! paper B §3), and tracking over successive sweeps.
//!
//! Coordinates are those of the simulator's `truth.json` (docs/design.md,
//! "Scene geometry and coordinates"): x, y in µm from the image's top-left
//! corner, pixel centres at `(i + 0.5)·um_per_px`; z in µm above focal plane 0 (plane k at `k·d`,
//! `d = SWING/N`, paper B Eq. 2), the stacker's `depth_um` convention.
//! Nothing here reads ground truth.
//!
//! Every method returns [`crate::Error::NotFound`] with the reason when the
//! object is not in view (no finger, one finger, an empty image, a circle cut
//! by the border), never a guess.

use crate::error::{Error, Result};

/// The image's pixel size and the sweep the images came from.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Geometry {
    /// Pixel size in the object plane, µm.
    pub um_per_px: f64,
    /// SWING, µm (paper B §2.1).
    pub swing_um: f64,
    /// N, the planes of the sweep.
    pub planes: usize,
}

impl Geometry {
    /// d = SWING/N, µm (paper B Eq. 2).
    pub fn plane_um(&self) -> f64 {
        self.swing_um / self.planes as f64
    }

    /// Pixel position (column, row, fractional, pixel centres at `i`) to µm.
    pub fn px_to_um(&self, px: [f64; 2]) -> [f64; 2] {
        [
            (px[0] + 0.5) * self.um_per_px,
            (px[1] + 0.5) * self.um_per_px,
        ]
    }

    /// µm to pixel position (inverse of [`Geometry::px_to_um`]).
    pub fn um_to_px(&self, um: [f64; 2]) -> [f64; 2] {
        [um[0] / self.um_per_px - 0.5, um[1] / self.um_per_px - 0.5]
    }

    /// z of a HEIGHT value, paper B Eq. (1): `z = H·SWING/256` µm.
    pub fn height_to_um(&self, h: f64) -> f64 {
        h * self.swing_um / 256.0
    }

    pub fn validate(&self) -> Result<()> {
        let ok = self.um_per_px.is_finite()
            && self.um_per_px > 0.0
            && self.swing_um.is_finite()
            && self.swing_um > 0.0
            && self.planes >= 1;
        if ok {
            Ok(())
        } else {
            Err(Error::InvalidParameter(format!(
                "locate: geometry {self:?} needs a positive pixel size, SWING and plane count"
            )))
        }
    }
}

/// Which localisation method produced a result (also `allfocus locate
/// --method`, through `clap::ValueEnum` behind the `cli` feature).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// Paper A §III.D: silhouettes of the AIF image, z from the partial-image
    /// IQM across the stack.
    #[cfg_attr(
        feature = "cli",
        value(help = "Paper A §IV.A: silhouettes of the AIF, z by partial-image IQM")
    )]
    Silhouette,
    /// Paper A §V.A: NCC template per focal image, then the partial IQM.
    #[cfg_attr(
        feature = "cli",
        value(help = "Paper A §V.A: NCC template per focal image, z by partial-image IQM")
    )]
    Template,
    /// Paper B §3.1: Line-Type Pattern Matching on the AIF, z from HEIGHT.
    #[cfg_attr(
        feature = "cli",
        value(help = "Paper B §3.1: Line-Type Pattern Matching, z from HEIGHT")
    )]
    #[default]
    Ltpm,
}

/// Which per-pixel z map a method reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ZSource {
    /// HEIGHT, `z = H·SWING/256` (paper B Eq. 1): whole planes, as the paper.
    Height,
    /// The stacker's sub-plane depth map (3-point Gaussian around k*).
    #[default]
    Depth,
}

/// How the glass enters the image (docs/design.md, "Scene geometry and
/// coordinates"; also `allfocus locate --layout`, through `clap::ValueEnum`
/// behind the `cli` feature).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
#[serde(rename_all = "lowercase")]
pub enum Layout {
    /// Paper A: needles from the right, tips at the left end of each
    /// silhouette; `upper` and `lower` by z.
    #[cfg_attr(
        feature = "cli",
        value(help = "Paper A: needles from the right, tips at their left end")
    )]
    #[default]
    Horizontal,
    /// Paper B: fingers from the bottom, tips up; `left` and `right` by x.
    #[cfg_attr(
        feature = "cli",
        value(help = "Paper B: fingers from the bottom, tips up")
    )]
    Vertical,
}

/// A located tip (finger, needle or pipette), in `truth.json`'s fields.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Tip {
    /// `left`/`right` (paper B), `upper`/`lower` (paper A), `pipette`.
    pub name: String,
    /// Tip position, µm.
    pub tip_um: [f64; 3],
    /// Tip position in the image, pixels (column, row).
    pub tip_px: [f64; 2],
    /// Angle of the glass to the object plane where the method measures it
    /// (paper B §3.1.4), degrees.
    pub inclination_deg: Option<f64>,
    pub method: Method,
    /// In [0, 1]: how well the evidence fits (method-specific, documented
    /// with each method).
    pub confidence: f64,
}

/// A located microsphere, in `truth.json`'s fields.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SphereFound {
    /// Centre, µm; z by Contour-Depth Averaging over HEIGHT (paper B Eq. 4).
    pub center_um: [f64; 3],
    pub radius_um: f64,
    pub center_px: [f64; 2],
    pub radius_px: f64,
    /// Contour-Depth Averaging over HEIGHT exactly as paper B Eq. (4), µm.
    #[serde(default)]
    pub z_height_um: f64,
    /// The same contour average over the sub-plane depth map, µm.
    pub z_depth_um: f64,
    /// Fraction of the contour's pixels with edge support, in [0, 1].
    pub confidence: f64,
}

pub(crate) fn not_found(what: impl Into<String>) -> Error {
    Error::NotFound(what.into())
}

pub mod ltpm;
pub mod overlay;
pub mod refine;
pub mod report;
pub mod silhouette;
pub mod spheres;
pub mod template;
pub mod track;
pub mod zfocus;
