//! The streaming stacker: configure once, push the frames of a sweep as they
//! arrive, `finish()` for the AIF image, the HEIGHT map and the rest, then go on
//! with the next sweep on the same buffers.
//!
//! Selection (docs/design.md, "Exact semantics of the core"; paper A §III.C):
//! for every pixel, k* is the LOWEST plane whose IQM equals the maximum over
//! the sweep, so results do not depend on the order frames arrive in. AIF(x,y) = I_{k*}(x,y). HEIGHT is paper B Eq. (1):
//! `HEIGHT = floor(256·k*/N)`, with N planes over SWING µm, `d = SWING/N` (Eq. 2).
//!
//! Memory does not grow with N: the state is O(1) per pixel (best key, AIF pixel,
//! the focus values beside the best plane, the last frame's focus value and a
//! running focus sum), never the whole stack.

pub mod cpu;
pub mod reference;

use std::sync::Arc;

use crate::error::{Error, Result};
use crate::focus::{FocusMeasure, FocusParams};
use crate::frame::{Frame, FrameView, PixelFormat};

/// Most planes one sweep can have (the plane index map is u16).
pub const MAX_PLANES: usize = 65535;

/// Marks a neighbour focus value that was not seen beside the best plane.
pub const UNKNOWN: u32 = u32::MAX;

/// Everything that defines a sweep; fixed for the life of a [`Stacker`].
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StackConfig {
    pub width: u32,
    pub height: u32,
    pub format: PixelFormat,
    /// N, the number of focal planes per sweep (paper B: N = 30·FRAME).
    pub planes: usize,
    /// SWING, the focal range of the sweep in µm (paper B §2.1).
    pub swing_um: f32,
    pub focus: FocusParams,
    /// The focus measure selected by (paper A's IQM unless set).
    #[serde(default)]
    pub measure: FocusMeasure,
}

impl StackConfig {
    /// A config with the paper's IQM setting and one µm per plane.
    pub fn new(width: u32, height: u32, format: PixelFormat, planes: usize) -> Self {
        StackConfig {
            width,
            height,
            format,
            planes,
            swing_um: planes as f32,
            focus: FocusParams::default(),
            measure: FocusMeasure::Iqm,
        }
    }

    pub fn with_measure(mut self, measure: FocusMeasure) -> Self {
        self.measure = measure;
        self
    }

    pub fn with_swing(mut self, swing_um: f32) -> Self {
        self.swing_um = swing_um;
        self
    }

    pub fn with_focus(mut self, focus: FocusParams) -> Self {
        self.focus = focus;
        self
    }

    /// The plane spacing d = SWING / N of paper B Eq. (2), in µm.
    pub fn plane_um(&self) -> f32 {
        self.swing_um / self.planes as f32
    }

    pub fn pixels(&self) -> usize {
        self.width as usize * self.height as usize
    }

    /// Rejects every configuration the engines cannot honour exactly.
    pub fn validate(&self) -> Result<()> {
        if self.width == 0 || self.height == 0 {
            return Err(Error::ZeroSize {
                width: self.width,
                height: self.height,
            });
        }
        if self.planes == 0 {
            return Err(Error::EmptyStack);
        }
        if self.planes > MAX_PLANES {
            return Err(Error::InvalidParameter(format!(
                "{} planes: at most {MAX_PLANES} are supported",
                self.planes
            )));
        }
        if !(self.swing_um.is_finite() && self.swing_um > 0.0) {
            return Err(Error::InvalidParameter(format!(
                "SWING must be a positive number of µm, got {}",
                self.swing_um
            )));
        }
        (self.width as usize)
            .checked_mul(self.height as usize)
            .and_then(|n| n.checked_mul(16))
            .ok_or_else(|| Error::InvalidParameter("frame size overflows memory".into()))?;
        self.measure.validate(&self.focus, self.format)
    }

    /// The parameters the shaders and their CPU twins share.
    pub fn sweep_params(&self) -> SweepParams {
        SweepParams {
            width: self.width,
            height: self.height,
            planes: self.planes as u32,
            format: self.format.code(),
            dispersion_radius: self.focus.dispersion_radius,
            area_radius: self.focus.area_radius,
            plane_um: self.plane_um(),
            measure: self.measure.code(),
        }
    }
}

/// Sweep parameters shared verbatim by the WGSL shaders (as a uniform) and by
/// their CPU twins, so both read the same numbers.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct SweepParams {
    pub width: u32,
    pub height: u32,
    pub planes: u32,
    /// [`PixelFormat::code`].
    pub format: u32,
    pub dispersion_radius: u32,
    pub area_radius: u32,
    /// d = SWING / N in µm.
    pub plane_um: f32,
    /// [`FocusMeasure::code`].
    pub measure: u32,
}
const _: () = assert!(std::mem::size_of::<SweepParams>() == 32);

/// Which neighbour of the current plane the previous push was; it tells the
/// engines whether the focus values beside the best plane can be kept.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum Neighbour {
    /// The previous push was plane k − 1 (an up-sweep).
    Below = 0,
    /// The previous push was plane k + 1 (a down-sweep).
    Above = 1,
    /// Anything else (first frame, shuffled order): no neighbour is kept.
    None = 2,
}

/// What one pixel's finalisation yields (the CPU twin of `finalize.wgsl`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Finalized {
    pub height: u8,
    pub depth_um: f32,
    pub confidence: f32,
}

/// HEIGHT of paper B Eq. (1): `floor(256·k*/N)`.
#[inline]
pub fn height_of(plane: u32, planes: u32) -> u8 {
    ((256 * plane) / planes) as u8
}

/// The reciprocal [`height_by_recip`] multiplies by for N planes: `⌈2⁴⁰/N⌉`.
#[inline]
pub fn height_recip(planes: u32) -> u64 {
    (1u64 << 40).div_ceil(planes.max(1) as u64)
}

/// [`height_of`] without an integer division, for vector loops: `recip` is
/// [`height_recip`]`(N)` = m, and `HEIGHT = ⌊k·m / 2³²⌋`, which is exact for
/// every k < N ≤ 65535. With `256k = qN + ρ` (0 ≤ ρ < N) and `m = 2⁴⁰/N + e`
/// (0 ≤ e < 1), `k·m / 2³² = q + ρ/N + k·e/2³²`, and the error `k·e/2³²` is
/// below `1/N ≤ (N − ρ)/N` since `k·N < 2³²`. A plane k ≥ N (never reached)
/// saturates to 255.
///
/// All integer: a float-to-u8 `as` cast saturates, and LLVM does not
/// vectorise that, which made the whole finalisation scalar.
#[inline(always)]
pub fn height_by_recip(plane: u32, recip: u64) -> u8 {
    // k ≤ 0xffff keeps the product below 2⁵⁶; 0xffff ≥ N still maps to 255.
    ((plane.min(0xffff) as u64 * recip) >> 32).min(255) as u8
}

/// Natural logarithm of a positive, normal f32, by its exponent and the
/// series `ln m = 2·atanh((m−1)/(m+1))` on the mantissa m ∈ [1, 2) (absolute
/// error below 2·10⁻⁶). Hand-written rather than `f32::ln` because libm's call
/// does not vectorise and dominated the finalisation; the shader uses the
/// same series, so both backends round alike.
#[inline(always)]
pub fn fast_ln(x: f32) -> f32 {
    let bits = x.to_bits();
    let exponent = ((bits >> 23) & 0xff) as i32 - 127;
    let m = f32::from_bits((bits & 0x007f_ffff) | 0x3f80_0000);
    let t = (m - 1.0) / (m + 1.0);
    let t2 = t * t;
    let series = 1.0 + t2 * (1.0 / 3.0 + t2 * (1.0 / 5.0 + t2 * (1.0 / 7.0 + t2 * (1.0 / 9.0))));
    exponent as f32 * std::f32::consts::LN_2 + 2.0 * t * series
}

/// Sub-plane offset of the focus peak from the values at k*−1, k*, k*+1: a
/// 3-point Gaussian fit `δ = (ln l − ln r) / (2 (ln l − 2 ln c + ln r))`, the
/// parabola `δ = (l − r) / (2 (l − 2c + r))` where a value is zero, 0 where the
/// curve is flat; clamped to ±½. Written in f32 exactly as the shader is.
#[inline(always)]
pub fn peak_offset(left: u32, centre: u32, right: u32) -> f32 {
    let logs = [left, centre, right].map(|v| fast_ln(v as f32));
    peak_offset_from_logs(left, centre, right, logs)
}

/// [`peak_offset`] given `ln` of the three values, so that a caller can take
/// the logarithms of many pixels in one vector loop.
#[inline(always)]
pub fn peak_offset_from_logs(left: u32, centre: u32, right: u32, logs: [f32; 3]) -> f32 {
    let (l, c, r) = (left as f32, centre as f32, right as f32);
    // Both fits are computed and one is selected, so that loops over pixels
    // vectorise; the one not selected may be garbage (ln 0, a zero divisor).
    let gaussian = left > 0 && centre > 0 && right > 0;
    let [ll, lc, lr] = logs;
    let num = if gaussian { ll - lr } else { l - r };
    let den = if gaussian {
        2.0 * (ll - 2.0 * lc + lr)
    } else {
        2.0 * (l - 2.0 * c + r)
    };
    let offset = num / den;
    if den < 0.0 {
        offset.clamp(-0.5, 0.5)
    } else {
        0.0
    }
}

/// Finalises one pixel: HEIGHT (Eq. 1), depth in µm above plane 0 refined to
/// sub-plane precision where both neighbours of k* were seen (never at the
/// stack ends), and the confidence `1 − mean/max` of the pixel's focus curve:
/// 0 for a flat curve (texture-less, noise only), towards 1 for a sharp, lone
/// peak. The mean is over all N planes (`sum / N`), so it does not depend on
/// the push order.
#[inline(always)]
pub fn finalize_pixel(
    p: &SweepParams,
    best_plane: u32,
    best_iqm: u32,
    left: u32,
    right: u32,
    sum_lo: u32,
    sum_hi: u32,
) -> Finalized {
    let offset = refined_offset(
        p,
        best_plane,
        left,
        right,
        peak_offset(left, best_iqm, right),
    );
    let sum = sum_hi as f32 * 4294967296.0 + sum_lo as f32;
    let (depth_um, confidence) = depth_and_confidence(p, best_plane, best_iqm, offset, sum);
    Finalized {
        height: height_of(best_plane, p.planes),
        depth_um,
        confidence,
    }
}

/// The sub-plane offset [`finalize_pixel`] applies: `offset` where both
/// neighbours of k* were seen and k* is not at a stack end, else 0.
#[inline(always)]
pub fn refined_offset(p: &SweepParams, best_plane: u32, left: u32, right: u32, offset: f32) -> f32 {
    let interior = best_plane > 0 && best_plane + 1 < p.planes;
    let refine = interior && left != UNKNOWN && right != UNKNOWN;
    if refine {
        offset
    } else {
        0.0
    }
}

/// Depth in µm and confidence of [`finalize_pixel`] from the refined offset
/// and the focus sum over the sweep.
#[inline(always)]
pub fn depth_and_confidence(
    p: &SweepParams,
    best_plane: u32,
    best_iqm: u32,
    offset: f32,
    sum: f32,
) -> (f32, f32) {
    let depth_um = (best_plane as f32 + offset) * p.plane_um;
    let mean = sum / p.planes as f32;
    let ratio = (1.0 - mean / best_iqm as f32).max(0.0);
    let confidence = if best_iqm > 0 { ratio } else { 0.0 };
    (depth_um, confidence)
}

/// The result of one sweep.
#[derive(Debug, Clone, PartialEq)]
pub struct StackResult {
    pub width: u32,
    pub height: u32,
    pub planes: u32,
    pub swing_um: f32,
    /// Planes actually pushed in this sweep.
    pub planes_pushed: u32,
    /// The All-In-Focus image, in the input's format.
    pub aif: Frame,
    /// k*, the best plane of every pixel.
    pub index: Vec<u16>,
    /// HEIGHT of paper B Eq. (1); `z = HEIGHT·SWING/256` µm.
    pub height_map: Vec<u8>,
    /// The maximal IQM of every pixel (unnormalised).
    pub peak: Vec<u32>,
    /// Sub-plane depth in µm above plane 0.
    pub depth_um: Vec<f32>,
    /// Confidence in [0, 1), see [`finalize_pixel`].
    pub confidence: Vec<f32>,
    /// The regularised depth, µm above plane 0 (src/depth/mod.rs): empty
    /// until [`StackResult::regularize_depth`] runs; `depth_um` stays the
    /// paper's per-pixel depth.
    pub depth_regularized_um: Vec<f32>,
    /// Pixels whose depth is trusted (`mask.png`): empty until
    /// [`StackResult::regularize_depth`] runs.
    pub trusted: Vec<bool>,
}

impl StackResult {
    /// Regularises the depth (src/depth/mod.rs) into
    /// [`depth_regularized_um`](Self::depth_regularized_um) and
    /// [`trusted`](Self::trusted).
    pub fn regularize_depth(&mut self, params: &crate::depth::DepthFilterParams) -> Result<()> {
        let r = crate::depth::regularize(self, params)?;
        self.depth_regularized_um = r.depth_um;
        self.trusted = r.mask;
        Ok(())
    }

    /// The best depth there is: the regularised one when it was made, else
    /// the paper's.
    pub fn best_depth_um(&self) -> &[f32] {
        if self.depth_regularized_um.is_empty() {
            &self.depth_um
        } else {
            &self.depth_regularized_um
        }
    }
}

/// Which backend to run on (also the CLI's `--backend`, through
/// `clap::ValueEnum` behind the `cli` feature).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
#[serde(rename_all = "lowercase")]
pub enum Backend {
    /// A hardware GPU when there is one, else the CPU.
    Auto,
    Cpu,
    /// The wgpu adapter, software (lavapipe) or not.
    Gpu,
}

/// The backend a stacker runs on, and why.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct BackendChoice {
    /// `cpu` or `gpu`.
    pub backend: Backend,
    /// The adapter's name on the GPU backend.
    pub adapter: Option<String>,
    pub reason: String,
}

/// Which pixels of a pushed frame take part in the selection: one span
/// `[x0, x1)` per output row ([`crate::align::warp::Tables::coverage`]), or
/// empty for all of them. Outside its row's span a frame's focus value is
/// taken as 0 before the running max (docs/design.md, "Exact semantics").
pub type Cover = [[u32; 2]];

/// One engine's side of a sweep; [`Stacker`] validates before calling.
pub(crate) trait SweepEngine: Send {
    fn push(&mut self, frame: FrameView<'_>, plane: u32, neighbour: Neighbour) -> Result<()> {
        self.push_covered(frame, plane, neighbour, &[])
    }
    /// [`SweepEngine::push`] with the frame's [`Cover`] (checked by the
    /// caller: empty, or one span per row).
    fn push_covered(
        &mut self,
        frame: FrameView<'_>,
        plane: u32,
        neighbour: Neighbour,
        cover: &Cover,
    ) -> Result<()>;
    /// [`SweepEngine::push_covered`] of `frame` warped by `tables` (checked
    /// against the frame and the sweep); an engine that does not warp on
    /// its device warps on the CPU into `scratch`
    /// ([`crate::align::warp::warp_into`]).
    fn push_warped(
        &mut self,
        frame: FrameView<'_>,
        tables: &crate::align::warp::Tables,
        cover: &Cover,
        plane: u32,
        neighbour: Neighbour,
        scratch: &mut Frame,
    ) -> Result<()> {
        crate::align::warp::warp_into(frame, tables, scratch)?;
        self.push_covered(scratch.view(), plane, neighbour, cover)
    }
    fn finish(&mut self, planes_pushed: u32) -> Result<StackResult>;
    /// [`SweepEngine::finish`] into an earlier result's buffers, where the
    /// engine can reuse them.
    fn finish_into(&mut self, planes_pushed: u32, out: &mut StackResult) -> Result<()> {
        *out = self.finish(planes_pushed)?;
        Ok(())
    }
    /// Processes the frames an engine holds back for batching; a no-op where
    /// nothing is held back.
    fn flush(&mut self) {}
}

/// The streaming stacker, on either backend.
pub struct Stacker {
    config: StackConfig,
    engine: Box<dyn SweepEngine>,
    choice: BackendChoice,
    pushed: Vec<bool>,
    pushed_count: usize,
    last_plane: Option<usize>,
    /// The CPU warp's output for [`Stacker::push_warped`].
    warp_scratch: Frame,
    /// The warped frame's [`Cover`].
    cover: Vec<[u32; 2]>,
}

impl Stacker {
    /// A stacker on the chosen backend. `Auto` takes a hardware GPU when one
    /// is found and the CPU otherwise (a software rasteriser such as lavapipe
    /// is 10–25× slower than the CPU path on the same cores). The GPU context
    /// is the process's one for the adapter ([`crate::gpu::shared_context`],
    /// [`crate::gpu::auto_context`]), shared by every stacker.
    pub fn new(config: StackConfig, backend: Backend) -> Result<Self> {
        config.validate()?;
        match backend {
            Backend::Cpu => Ok(Self::cpu_with_reason(config, "requested")),
            Backend::Gpu => {
                let ctx = crate::gpu::shared_context()?;
                Self::with_gpu(config, ctx, crate::gpu::GpuOptions::default())
            }
            Backend::Auto => match crate::gpu::auto_context() {
                Ok(ctx) => {
                    let mut s = Self::with_gpu(config, ctx, crate::gpu::GpuOptions::default())?;
                    s.choice.reason = "auto: hardware GPU found".into();
                    Ok(s)
                }
                Err(reason) => Ok(Self::cpu_with_reason(config, &reason)),
            },
        }
    }

    fn cpu_with_reason(config: StackConfig, reason: &str) -> Self {
        let engine = Box::new(cpu::CpuStacker::new(&config));
        Self::from_engine(
            config,
            engine,
            BackendChoice {
                backend: Backend::Cpu,
                adapter: None,
                reason: reason.to_string(),
            },
        )
    }

    /// A stacker on a GPU context the caller made (or passed its own
    /// `wgpu::Device`/`Queue` into, see [`crate::gpu::GpuContext::from_device`]).
    pub fn with_gpu(
        config: StackConfig,
        ctx: Arc<crate::gpu::GpuContext>,
        options: crate::gpu::GpuOptions,
    ) -> Result<Self> {
        config.validate()?;
        let adapter = ctx.adapter_name();
        let engine = Box::new(crate::gpu::GpuStacker::new(ctx, &config, options)?);
        Ok(Self::from_engine(
            config,
            engine,
            BackendChoice {
                backend: Backend::Gpu,
                adapter: Some(adapter),
                reason: "requested".into(),
            },
        ))
    }

    fn from_engine(
        config: StackConfig,
        engine: Box<dyn SweepEngine>,
        choice: BackendChoice,
    ) -> Self {
        Stacker {
            engine,
            choice,
            pushed: vec![false; config.planes],
            pushed_count: 0,
            last_plane: None,
            warp_scratch: Frame::zeros(1, 1, config.format).expect("a 1x1 frame"),
            cover: Vec::new(),
            config,
        }
    }

    pub fn config(&self) -> &StackConfig {
        &self.config
    }

    /// The backend in use and why it was chosen.
    pub fn backend(&self) -> &BackendChoice {
        &self.choice
    }

    /// Planes pushed so far in the current sweep.
    pub fn planes_pushed(&self) -> usize {
        self.pushed_count
    }

    /// Feeds the frame taken at focal plane `plane` (0 ≤ plane < N), in any order.
    pub fn push<'a>(&mut self, frame: impl Into<FrameView<'a>>, plane: usize) -> Result<()> {
        let frame = frame.into();
        let neighbour = self.check(frame, (frame.width(), frame.height()), plane)?;
        self.engine.push(frame, plane as u32, neighbour)?;
        self.pushed_plane(plane);
        Ok(())
    }

    /// [`Stacker::push`] of `frame` resampled into the reference geometry by
    /// `tables` ([`crate::align::warp`]: the frame is
    /// `tables.params.src_width`×`src_height`, the output the sweep's size),
    /// the stream's align stage before the focus measure (docs/design.md).
    /// The GPU backend warps on the device (`shaders/warp.wgsl`) straight
    /// into the frame's slot; the CPU backend runs
    /// [`crate::align::warp::warp_into`]. Both give the same pixels.
    ///
    /// A pixel the frame does not cover ([`crate::align::warp::Tables::covered`])
    /// takes no part in this plane's selection: its focus value counts as
    /// 0 (also for the neighbours' values and the focus sum), so any
    /// covering plane with a positive focus wins there. Where no plane's
    /// value is positive (no plane covers the pixel, or all are flat) the
    /// usual rule holds: the lowest plane pushed wins, its AIF pixel then
    /// the warp's clamped border. A covered pixel whose focus window
    /// reaches uncovered ones still competes (docs/design.md, "Exact
    /// semantics"). The reference plane covers everything.
    pub fn push_warped<'a>(
        &mut self,
        frame: impl Into<FrameView<'a>>,
        plane: usize,
        tables: &crate::align::warp::Tables,
    ) -> Result<()> {
        let frame = frame.into();
        tables.check_frame(&frame)?;
        let p = tables.params;
        let neighbour = self.check(frame, (p.width, p.height), plane)?;
        tables.coverage(0, &mut self.cover);
        self.engine.push_warped(
            frame,
            tables,
            &self.cover,
            plane as u32,
            neighbour,
            &mut self.warp_scratch,
        )?;
        self.pushed_plane(plane);
        Ok(())
    }

    /// [`Stacker::push_warped`] of a frame that was warped by `tables`
    /// already (`warped` is [`crate::align::warp::warp_into`]'s output, of
    /// the sweep's size): the same result, without warping again.
    pub fn push_prewarped<'a>(
        &mut self,
        warped: impl Into<FrameView<'a>>,
        plane: usize,
        tables: &crate::align::warp::Tables,
    ) -> Result<()> {
        let warped = warped.into();
        tables.check()?;
        let p = tables.params;
        if (warped.width(), warped.height()) != (p.width, p.height) {
            return Err(Error::SizeMismatch {
                want_w: p.width,
                want_h: p.height,
                got_w: warped.width(),
                got_h: warped.height(),
            });
        }
        let neighbour = self.check(warped, (p.width, p.height), plane)?;
        tables.coverage(0, &mut self.cover);
        self.engine
            .push_covered(warped, plane as u32, neighbour, &self.cover)?;
        self.pushed_plane(plane);
        Ok(())
    }

    /// Checks a push of `frame` whose output is `size` at `plane`; the
    /// neighbour it is of the last push.
    fn check(&self, frame: FrameView<'_>, size: (u32, u32), plane: usize) -> Result<Neighbour> {
        let c = &self.config;
        if size != (c.width, c.height) {
            return Err(Error::SizeMismatch {
                want_w: c.width,
                want_h: c.height,
                got_w: size.0,
                got_h: size.1,
            });
        }
        if frame.format() != c.format {
            return Err(Error::FormatMismatch {
                want: c.format,
                got: frame.format(),
            });
        }
        if plane >= c.planes {
            return Err(Error::PlaneOutOfRange {
                plane,
                planes: c.planes,
            });
        }
        if self.pushed[plane] {
            return Err(Error::DuplicatePlane(plane));
        }
        Ok(match self.last_plane {
            Some(last) if last + 1 == plane => Neighbour::Below,
            Some(last) if last == plane + 1 => Neighbour::Above,
            _ => Neighbour::None,
        })
    }

    fn pushed_plane(&mut self, plane: usize) {
        self.pushed[plane] = true;
        self.pushed_count += 1;
        self.last_plane = Some(plane);
    }

    /// Processes now the frames the engine holds for batching (the CPU
    /// backend works on up to [`cpu::BATCH`] frames at a time, and hands
    /// them to its thread pool, waiting only for a batch already there), so
    /// that [`Stacker::finish`] has only the finalisation left. A real-time
    /// loop calls it when it has nothing else to do: it lowers the latency
    /// after a sweep's last frame at the price of smaller batches. The
    /// results do not change.
    pub fn flush(&mut self) {
        self.engine.flush();
    }

    /// Ends the sweep: returns its result and resets the state (keeping every
    /// buffer) for the next one. Planes never pushed simply did not compete.
    pub fn finish(&mut self) -> Result<StackResult> {
        if self.pushed_count == 0 {
            return Err(Error::EmptyStack);
        }
        let result = self.engine.finish(self.pushed_count as u32)?;
        self.reset_sweep();
        Ok(result)
    }

    /// [`Stacker::finish`] into the buffers of an earlier result, which a
    /// real-time loop keeps to avoid allocating every sweep.
    pub fn finish_into(&mut self, out: &mut StackResult) -> Result<()> {
        if self.pushed_count == 0 {
            return Err(Error::EmptyStack);
        }
        self.engine.finish_into(self.pushed_count as u32, out)?;
        // What an earlier sweep's regularisation left is not this sweep's.
        out.depth_regularized_um.clear();
        out.trusted.clear();
        self.reset_sweep();
        Ok(())
    }

    fn reset_sweep(&mut self) {
        self.pushed.iter_mut().for_each(|p| *p = false);
        self.pushed_count = 0;
        self.last_plane = None;
    }
}

/// Asserts that every output of `got` equals `want`'s, for the engines' unit
/// tests. (The neighbours and the running sum behind depth and confidence see
/// every frame once, in order: a batch lost, repeated or reordered changes
/// those.)
#[cfg(test)]
pub(crate) fn assert_same(got: &StackResult, want: &StackResult, tag: &str) {
    assert_eq!(got.index, want.index, "{tag}");
    assert_eq!(got.aif, want.aif, "{tag}");
    assert_eq!(got.height_map, want.height_map, "{tag}");
    assert_eq!(got.peak, want.peak, "{tag}");
    assert_eq!(got.depth_um, want.depth_um, "{tag}");
    assert_eq!(got.confidence, want.confidence, "{tag}");
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::align::warp::{warp, Tables, WarpParams};
    use crate::align::Transform;
    use crate::focus::FocusParams;

    /// `push_warped` on the CPU backend equals `push_prewarped` of the CPU
    /// warp's frame and the reference stacker on the warped frames with
    /// the uncovered focus values 0; tables or frames that do not fit the
    /// sweep are errors that push nothing.
    #[test]
    fn push_warped_on_the_cpu_equals_the_covered_reference() {
        let (sw, sh, w, h) = (23, 17, 21, 19);
        let config = StackConfig::new(w, h, PixelFormat::Rgb8, 3).with_focus(FocusParams {
            dispersion_radius: 1,
            area_radius: 2,
        });
        let frames: Vec<Frame> = (0..3u32)
            .map(|k| {
                let v = (0..sw * sh * 3).map(|i| ((i * 37 + k * 101) % 251) as u8);
                Frame::rgb8(sw, sh, v.collect()).unwrap()
            })
            .collect();
        let params = WarpParams {
            width: w,
            height: h,
            src_width: sw,
            src_height: sh,
        };
        let m = |k: usize| Transform::similarity(1.0 + 0.02 * k as f64, 0.01, 1.5, -0.75);
        let tables: Vec<Tables> = (0..3)
            .map(|k| Tables::new(&m(k), params).unwrap())
            .collect();
        let mut warped = Stacker::new(config, Backend::Cpu).unwrap();
        let mut pre = Stacker::new(config, Backend::Cpu).unwrap();
        let mut plain = Vec::new();
        for (k, f) in frames.iter().enumerate() {
            warped.push_warped(f, k, &tables[k]).unwrap();
            plain.push(warp(f, &m(k), w, h).unwrap());
            pre.push_prewarped(&plain[k], k, &tables[k]).unwrap();
        }
        let got = warped.finish().unwrap();
        assert_same(&pre.finish().unwrap(), &got, "prewarped");
        let views: Vec<FrameView<'_>> = plain.iter().map(|f| f.view()).collect();
        let want = reference::stack_reference_covered(&config, &views, &|k, x, y| {
            tables[k].covered(x as usize, y as usize)
        })
        .unwrap();
        assert_same(&got, &want, "reference");
        assert_ne!(
            reference::stack_reference(&config, &views).unwrap().index,
            got.index,
            "the cover changed nothing"
        );
        let wrong_out = Tables::new(
            &m(0),
            WarpParams {
                width: w + 1,
                ..params
            },
        )
        .unwrap();
        assert!(warped.push_warped(&frames[0], 0, &wrong_out).is_err());
        let t = Tables::new(&m(0), params).unwrap();
        let other = Frame::rgb8(sw, sh + 1, vec![0; (sw * (sh + 1) * 3) as usize]).unwrap();
        assert!(warped.push_warped(&other, 0, &t).is_err());
        let mut short = t.clone();
        short.row_v.pop();
        assert!(warped.push_warped(&frames[0], 0, &short).is_err());
        assert!(warped.push_prewarped(&frames[0], 0, &t).is_err());
        assert!(warped.push_prewarped(&plain[0], 0, &short).is_err());
        assert_eq!(warped.planes_pushed(), 0);
    }
}
