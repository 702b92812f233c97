//! Depth regularisation: the stage after [`Stacker::finish`](crate::Stacker::finish)
//! that turns the per-pixel depth of the paper's argmax (paper B Eq. 1–3,
//! refined to sub-plane precision) into a depth map that holds on real
//! scenes: smooth where the surface is smooth, sharp at the edges of the
//! AIF, and filled from trusted neighbours where there is no texture (the
//! argmax there picks a plane by noise).
//!
//! The filter is a confidence-weighted normalised convolution (Knutsson &
//! Westin 1993) run through the edge-aware recursive filter of the domain
//! transform (Gastal & Oliveira, SIGGRAPH 2011, Eq. 11 and §5.2), guided by
//! the AIF:
//!
//! ```text
//! D̃ = RF(w·D) / RF(w),   w = ((c − c₀)/(1 − c₀))₊^p
//! ```
//!
//! with `c` the stack's confidence (`1 − mean/max` of the focus curve) and
//! `RF` the recursive filter whose feedback between neighbours x−1 and x is
//! `a^(1 + σs/σr·Σ|ΔI|)`: it spreads over flat areas of the guide and stops
//! at its edges. Trusted pixels (confidence at least `c_t` and raw depth
//! within a tolerance of D̃) keep the paper's depth: the filter fills and
//! cleans, it does not move depth that the focus curve measured well (on a
//! sloped or curved surface an average would). It is O(1) per pixel, memory flat in N (it sees only the
//! per-pixel state), and deterministic: every row and column is one
//! sequential recursion, so neither the thread count nor the band sizes
//! change a bit. docs/design.md places it in the data flow; docs/accuracy.md
//! has the figures that chose it and its defaults.

mod filter;
mod halo;

pub use filter::{regularize, Regularized};

use crate::error::{Error, Result};

/// `--depth-filter`: how the stack's depth map is regularised.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
#[serde(rename_all = "kebab-case")]
pub enum DepthFilter {
    /// The paper's per-pixel depth, as it is (`depth_raw.tif`).
    None,
    /// Confidence-weighted, edge-aware normalised convolution guided by the
    /// AIF (the domain transform's recursive filter).
    #[default]
    EdgeAware,
}

/// Parameters of [`regularize`].
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DepthFilterParams {
    /// σs, the filter's spatial extent in pixels: how far trusted depth is
    /// carried into texture-less areas.
    pub sigma_space_px: f32,
    /// σr, the guide's edge strength (fraction of full scale) at which the
    /// filter stops spreading.
    pub sigma_range: f32,
    /// Iterations of the horizontal and vertical passes (the paper uses 3).
    pub iterations: u32,
    /// `c₀`: a pixel whose confidence is at or below it lends no weight.
    pub confidence_floor: f32,
    /// `p`: how steeply the weight grows with the confidence above `c₀`.
    pub weight_power: f32,
    /// `c_t`: a pixel is trusted (`mask.png`, and keeps its raw depth) when
    /// its confidence is at least this and its raw depth agrees with the
    /// filtered one within `trust_tolerance_planes`.
    pub trust_confidence: f32,
    pub trust_tolerance_planes: f32,
    /// `c_k0`: a consistent pixel keeps a share of its raw depth that rises
    /// from 0 at this confidence to 1 at `c_k0 + 0.2`.
    pub keep_raw_from: f32,
    /// Halo suppression (src/depth/halo.rs): pixels whose AIF gradient is
    /// under half the strongest within this radius lend no weight; 0 = off.
    pub halo_radius_px: u32,
}

impl Default for DepthFilterParams {
    fn default() -> Self {
        DepthFilterParams {
            sigma_space_px: 24.0,
            sigma_range: 0.08,
            iterations: 3,
            confidence_floor: 0.2,
            weight_power: 6.0,
            trust_confidence: 0.4,
            trust_tolerance_planes: 1.5,
            keep_raw_from: 0.55,
            halo_radius_px: 20,
        }
    }
}

impl DepthFilterParams {
    /// Rejects parameters the filter cannot use.
    pub fn validate(&self) -> Result<()> {
        let bad = |what: &str| Err(Error::InvalidParameter(what.to_string()));
        if !(self.sigma_space_px.is_finite() && self.sigma_space_px > 0.0) {
            return bad("depth filter: sigma_space_px must be a positive number");
        }
        if self.sigma_space_px > 1.0e5 {
            return bad("depth filter: sigma_space_px must be at most 100000");
        }
        if !(self.sigma_range.is_finite() && self.sigma_range > 0.0) {
            return bad("depth filter: sigma_range must be a positive number");
        }
        if self.iterations == 0 || self.iterations > 10 {
            return bad("depth filter: iterations must be 1 … 10");
        }
        if !(0.0..1.0).contains(&self.confidence_floor) {
            return bad("depth filter: confidence_floor must be in [0, 1)");
        }
        if !(self.weight_power.is_finite() && (0.0..=32.0).contains(&self.weight_power)) {
            return bad("depth filter: weight_power must be in [0, 32]");
        }
        if !(0.0..=1.0).contains(&self.trust_confidence) {
            return bad("depth filter: trust_confidence must be in [0, 1]");
        }
        if self.halo_radius_px > 1000 {
            return bad("depth filter: halo_radius_px must be at most 1000");
        }
        if !(0.0..=1.0).contains(&self.keep_raw_from) {
            return bad("depth filter: keep_raw_from must be in [0, 1]");
        }
        if !(self.trust_tolerance_planes.is_finite() && self.trust_tolerance_planes >= 0.0) {
            return bad("depth filter: trust_tolerance_planes must be ≥ 0");
        }
        Ok(())
    }
}

/// The weight a pixel lends to its neighbours: `((c − c₀)/(1 − c₀))₊^p`.
#[inline]
pub fn confidence_weight(confidence: f32, params: &DepthFilterParams) -> f32 {
    let floor = params.confidence_floor;
    let t = ((confidence - floor) / (1.0 - floor)).clamp(0.0, 1.0);
    if t.is_nan() {
        0.0
    } else {
        let p = params.weight_power;
        if p == p.round() {
            t.powi(p as i32)
        } else {
            t.powf(p)
        }
    }
}
