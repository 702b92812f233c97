//! The float tolerances of GPU ≡ CPU, stated once (docs/design.md, "Exact
//! semantics of the core"): `allfocus verify`, `tests/gpu.rs` and
//! [`crate::gpu::GpuStacker`]'s docs all mean these. Integer outputs (index,
//! HEIGHT, peak, AIF, warped pixels) have none: they are equal or wrong.

use crate::focus::measure_reference;
use crate::frame::Frame;
use crate::stack::StackConfig;

/// `|Δdepth| ≤ DEPTH_PLANES · d` µm, d = SWING/N the plane spacing.
pub const DEPTH_PLANES: f32 = 1e-3;

/// `|Δconfidence| ≤ CONFIDENCE`.
pub const CONFIDENCE: f32 = 1e-5;

/// Where the 3-point fit is ill-conditioned ([`ill_conditioned`]), the
/// offset may land anywhere in the ±½-plane clamp: `|Δdepth| ≤
/// ILL_CONDITIONED_DEPTH_PLANES · d`.
pub const ILL_CONDITIONED_DEPTH_PLANES: f32 = 0.501;

/// The fit's denominator is "within rounding of 0" when it is at most this
/// many f32 epsilons of the sum of its terms' magnitudes.
pub const ILL_CONDITIONED_EPSILONS: f32 = 64.0;

/// Whether the 3-point fit of pixel `i` at plane `k` is ill-conditioned: its
/// denominator `ln l − 2 ln c + ln r` (`l − 2c + r` where a value is 0) is
/// within [`ILL_CONDITIONED_EPSILONS`] f32 epsilons of its terms, so a device
/// rounding a multiply-add or a division differently may move the offset
/// anywhere in ±½ plane. `frames[k]` is plane k's frame as measured.
pub fn ill_conditioned(config: &StackConfig, frames: &[Frame], k: usize, i: usize) -> bool {
    if k == 0 || k + 1 >= frames.len() {
        return false;
    }
    let w = config.width as usize;
    let (x, y) = ((i % w) as u32, (i / w) as u32);
    let v =
        |k: usize| measure_reference(&frames[k].view(), config.measure, &config.focus, x, y) as f32;
    let (l, c, r) = (v(k - 1), v(k), v(k + 1));
    let (terms, den) = if l > 0.0 && c > 0.0 && r > 0.0 {
        let (ll, lc, lr) = (l.ln(), c.ln(), r.ln());
        (ll.abs() + 2.0 * lc.abs() + lr.abs(), ll - 2.0 * lc + lr)
    } else {
        (l + 2.0 * c + r, l - 2.0 * c + r)
    };
    den.abs() <= ILL_CONDITIONED_EPSILONS * f32::EPSILON * terms
}

/// Whether a GPU depth `gpu` of pixel `i` (best plane `k`) is within
/// tolerance of the CPU's `cpu`.
pub fn depth_within(
    config: &StackConfig,
    frames: &[Frame],
    k: usize,
    i: usize,
    cpu: f32,
    gpu: f32,
) -> bool {
    let d = config.plane_um();
    let err = (gpu - cpu).abs();
    cpu.to_bits() == gpu.to_bits()
        || err <= DEPTH_PLANES * d
        || (err <= ILL_CONDITIONED_DEPTH_PLANES * d && ill_conditioned(config, frames, k, i))
}

/// Whether a GPU confidence is within tolerance of the CPU's.
pub fn confidence_within(cpu: f32, gpu: f32) -> bool {
    cpu.to_bits() == gpu.to_bits() || (gpu - cpu).abs() <= CONFIDENCE
}

/// The tolerances as they are reported (`verify`'s JSON).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Tolerances {
    pub depth_planes: f32,
    pub confidence: f32,
    pub ill_conditioned_depth_planes: f32,
    pub ill_conditioned_epsilons: f32,
}

/// The constants of this module.
pub const TOLERANCES: Tolerances = Tolerances {
    depth_planes: DEPTH_PLANES,
    confidence: CONFIDENCE,
    ill_conditioned_depth_planes: ILL_CONDITIONED_DEPTH_PLANES,
    ill_conditioned_epsilons: ILL_CONDITIONED_EPSILONS,
};
