//! GPU ≡ CPU on the user's own adapter and frames (`allfocus verify`,
//! docs/verify.md): each [`Case`] runs on the CPU and on a GPU context, and
//! every output is compared, integers exactly, floats within
//! [`tolerance`] (docs/design.md, "Exact semantics of the core").
//!
//! The stages compared are those with a GPU twin ([`Stage`]): the warp
//! (`gpu::Warper`), the stream's warped pushes, and the stack (focus
//! measure, selection and finalisation of [`crate::Stacker`]). The depth
//! filter and the depth-guided fusion run on the CPU for either backend and
//! are listed as not covered ([`report::not_covered`]); a stage that gains a
//! GPU twin becomes one more [`Stage`] and one more arm of
//! [`Verifier::run`].

mod cases;
pub mod compare;
pub mod report;
pub mod tolerance;

use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use crate::align::warp::{warp_into, Tables};
use crate::error::{Error, Result};
use crate::frame::{Frame, Pixels};
use crate::gpu::layout::{Plan, PlanLimits};
use crate::gpu::{GpuContext, GpuOptions, Warper};
use crate::stack::{Backend, StackConfig, StackResult, Stacker};

pub use cases::{format_name, frame_cases, random_case, RandomSpec, PIXEL_FRAMES};
pub use compare::{compare_stacks, Difference, Mismatch, PixelDiff};
pub use report::{AdapterReport, CaseReport, Report, Status};

/// A stage with a GPU twin.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    /// `Stacker::push` of every frame, `finish`: index, AIF, HEIGHT, peak,
    /// depth and confidence.
    Stack,
    /// Each frame warped alone (`gpu::Warper` against `align::warp`).
    Warp,
    /// `Stacker::push_warped`: the warp in the stream, then the stack.
    WarpedStack,
}

impl Stage {
    pub const ALL: [Stage; 3] = [Stage::Stack, Stage::Warp, Stage::WarpedStack];

    pub fn name(self) -> &'static str {
        match self {
            Stage::Stack => "stack",
            Stage::Warp => "warp",
            Stage::WarpedStack => "warped-stack",
        }
    }
}

/// One comparison: a sweep, its frames, how they are pushed.
#[derive(Debug, Clone)]
pub struct Case {
    /// Unique in a run; also the folder of its images.
    pub name: String,
    pub stage: Stage,
    pub config: StackConfig,
    /// Plane k's frame (the warp's source frame for the warp stages).
    pub frames: Arc<[Frame]>,
    /// The planes pushed, in order (a plane pushed twice must be refused
    /// by both backends); the frames warped for [`Stage::Warp`].
    pub order: Vec<usize>,
    /// Plane k's warp tables (the warp stages only).
    pub warps: Arc<[Tables]>,
    /// Forces the GPU to cut the frame into bands of rows (a small binding
    /// limit), to test the banded path without huge frames.
    pub banded: bool,
}

/// How `verify` runs.
#[derive(Debug, Clone, Copy, Default)]
pub struct Options {
    /// TEST ONLY: changes one pixel of every case's GPU result after its
    /// readback (the centre of the AIF, or of the first warped frame), so that tests can check a
    /// wrong GPU is caught. Never set it otherwise: every case then fails.
    #[doc(hidden)]
    pub perturb_gpu: bool,
}

/// Runs cases on one GPU context (and the CPU), the warp pipeline made once.
pub struct Verifier {
    ctx: Arc<GpuContext>,
    warper: Option<Warper>,
    options: Options,
}

impl Verifier {
    pub fn new(ctx: Arc<GpuContext>, options: Options) -> Self {
        Verifier {
            ctx,
            warper: None,
            options,
        }
    }

    pub fn context(&self) -> &Arc<GpuContext> {
        &self.ctx
    }

    /// The adapter's part of a report, `cases` filled in later.
    pub fn adapter_report(&self) -> AdapterReport {
        let info = &self.ctx.info;
        AdapterReport {
            adapter: info.name.clone(),
            backend: format!("{:?}", info.backend),
            device_type: format!("{:?}", info.device_type),
            driver: format!("{} {}", info.driver, info.driver_info)
                .trim()
                .to_string(),
            cases: Vec::new(),
        }
    }

    /// Runs `case` on both backends and compares; on a mismatch writes the
    /// CPU, GPU and difference images of each differing output under
    /// `images/<case name>/`.
    pub fn run(&mut self, case: &Case, images: &Path) -> CaseReport {
        let start = Instant::now();
        let mut report = CaseReport {
            name: case.name.clone(),
            stage: case.stage.name().into(),
            status: Status::Pass,
            time_s: 0.0,
            bands: None,
            mismatches: Vec::new(),
            error: None,
            images: Vec::new(),
        };
        if let Err(e) = self.compare(case, &images.join(&case.name), &mut report) {
            report.status = Status::Error;
            report.error = Some(e.to_string());
        } else if !report.mismatches.is_empty() {
            report.status = Status::Fail;
        }
        report.time_s = start.elapsed().as_secs_f64();
        report
    }

    fn compare(&mut self, case: &Case, dir: &Path, report: &mut CaseReport) -> Result<()> {
        let mut diffs: Vec<(Difference, Vec<std::path::PathBuf>)> = Vec::new();
        let mut note = |d: Difference, cpu: &compare::Output, gpu: &compare::Output| {
            let images = report::write_images(dir, cpu, gpu, &d)?;
            diffs.push((d, images));
            Ok::<(), Error>(())
        };
        match case.stage {
            Stage::Warp => {
                let warper = match &mut self.warper {
                    Some(w) => w,
                    None => self.warper.insert(Warper::new(self.ctx.clone())?),
                };
                for (j, &k) in case.order.iter().enumerate() {
                    let cpu = cpu_warp(&case.frames[k], &case.warps[k])?;
                    let mut gpu = warper.warp(&case.frames[k], &case.warps[k])?;
                    if self.options.perturb_gpu && j == 0 {
                        perturb(&mut gpu);
                    }
                    let name = format!("warped{k}");
                    let c = compare::frame_output(name.clone(), cpu.view());
                    let g = compare::frame_output(name, gpu.view());
                    if let Some(d) = compare::compare(&c, &g, None) {
                        note(d, &c, &g)?;
                    }
                }
            }
            Stage::Stack | Stage::WarpedStack => {
                let options = self.gpu_options(case)?;
                if case.banded {
                    report.bands = Some(bands(&self.ctx, &case.config, options)?);
                }
                let mut gpu = Stacker::with_gpu(case.config, self.ctx.clone(), options)?;
                let mut cpu = Stacker::new(case.config, Backend::Cpu)?;
                let c = sweep(&mut cpu, case)?;
                let mut g = sweep(&mut gpu, case)?;
                if self.options.perturb_gpu {
                    perturb(&mut g.aif);
                }
                let measured = match case.stage {
                    Stage::WarpedStack => warped_frames(case)?,
                    _ => case.frames.to_vec(),
                };
                let (co, go) = (compare::stack_outputs(&c), compare::stack_outputs(&g));
                let depth = compare::DepthCheck {
                    config: &case.config,
                    frames: &measured,
                    index: &c.index,
                };
                for (c, g) in co.iter().zip(&go) {
                    if let Some(d) = compare::compare(c, g, Some(depth)) {
                        note(d, c, g)?;
                    }
                }
            }
        }
        for (d, images) in diffs {
            report.mismatches.push(d.mismatch);
            report.images.extend(images);
        }
        Ok(())
    }

    /// A binding limit that cuts the frame into about three bands, where
    /// the case asks for bands.
    fn gpu_options(&self, case: &Case) -> Result<GpuOptions> {
        if !case.banded {
            return Ok(GpuOptions::default());
        }
        let whole = Plan::new(&case.config, &plan_limits(&self.ctx, GpuOptions::default()))?;
        let s = whole.sizes(&whole.bands[0]);
        let largest = s.frames.max(s.iqm).max(s.state).max(s.out).max(s.point);
        let mut binding = (largest / 3).max(256);
        // Where a third cannot hold one row (and its halo), the least that can.
        for _ in 0..32 {
            let options = GpuOptions {
                max_binding_bytes: Some(binding),
            };
            match Plan::new(&case.config, &plan_limits(&self.ctx, options)) {
                Ok(_) => return Ok(options),
                Err(Error::DeviceLimit { .. }) => binding *= 2,
                Err(e) => return Err(e),
            }
        }
        Ok(GpuOptions::default())
    }
}

/// The limits the GPU stacker plans with (band count only: the rows one
/// IQM invocation walks do not change the bands).
fn plan_limits(ctx: &GpuContext, options: GpuOptions) -> PlanLimits {
    let l = &ctx.limits;
    let binding = l
        .max_storage_buffer_binding_size
        .min(l.max_buffer_size)
        .min(u32::MAX as u64);
    PlanLimits {
        max_binding: options
            .max_binding_bytes
            .map_or(binding, |m| binding.min(m)),
        max_buffer: l.max_buffer_size,
        offset_align: l.min_storage_buffer_offset_alignment,
        max_workgroups: l.max_compute_workgroups_per_dimension,
        seg_rows: 16,
    }
}

fn bands(ctx: &GpuContext, config: &StackConfig, options: GpuOptions) -> Result<usize> {
    Ok(Plan::new(config, &plan_limits(ctx, options))?.bands.len())
}

/// Pushes `case.order` (warped for [`Stage::WarpedStack`]) and finishes.
fn sweep(s: &mut Stacker, case: &Case) -> Result<StackResult> {
    let mut seen = vec![false; case.config.planes];
    for &k in &case.order {
        let frame = &case.frames[k];
        let pushed = match case.stage {
            Stage::WarpedStack => s.push_warped(frame, k, &case.warps[k]),
            _ => s.push(frame, k),
        };
        match (seen[k], pushed) {
            (false, r) => r?,
            (true, Err(Error::DuplicatePlane(_))) => {}
            (true, Ok(())) => {
                return Err(Error::InvalidParameter(format!(
                    "the {} backend accepted plane {k} twice in one sweep",
                    backend_name(s)
                )))
            }
            (true, Err(e)) => return Err(e),
        }
        seen[k] = true;
    }
    s.finish()
}

fn backend_name(s: &Stacker) -> &'static str {
    match s.backend().backend {
        Backend::Gpu => "GPU",
        _ => "CPU",
    }
}

fn cpu_warp(frame: &Frame, tables: &Tables) -> Result<Frame> {
    let p = tables.params;
    let mut out = Frame::zeros(p.width, p.height, frame.format())?;
    warp_into(frame.view(), tables, &mut out)?;
    Ok(out)
}

/// The frames a warped stack measures: each plane's CPU warp.
fn warped_frames(case: &Case) -> Result<Vec<Frame>> {
    (0..case.frames.len())
        .map(|k| cpu_warp(&case.frames[k], &case.warps[k]))
        .collect()
}

/// TEST ONLY ([`Options::perturb_gpu`]): flips the low bit of the centre
/// pixel's first sample.
fn perturb(f: &mut Frame) {
    let i = (f.height() / 2 * f.width() + f.width() / 2) as usize * f.format().channels();
    match f.pixels_mut() {
        Pixels::Gray8(v) | Pixels::Rgb8(v) => v[i] ^= 1,
        Pixels::Gray16(v) => v[i] ^= 1,
    }
}

#[cfg(test)]
mod tests;
