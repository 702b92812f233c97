//! The `stack` command's pipeline (alignment, stacking, depth filter,
//! fusion, crop) on frames held in memory: what the Python package's
//! `allfocus.stack` runs.
//!
//! It takes the same steps, in the same order and with the same branches, as
//! the command's `stack_to_dir_with` (src/cli/stack.rs), so that its outputs
//! are bit-identical to `allfocus stack`'s for the same frames and options
//! (python/tests/test_identity.py checks every file). Unlike the command it
//! never decodes a frame twice: every frame is at hand for the second passes.
//! [`Stacked::save`] writes through [`output::write_stack`], the command's
//! own writer.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use rayon::prelude::*;

use crate::align::{self, AlignMode, AlignOptions, Alignment};
use crate::depth::{DepthFilter, DepthFilterParams};
use crate::error::{Error, Result};
use crate::focus::{FocusMeasure, FocusParams};
use crate::frame::{Frame, FrameView, PixelFormat, PixelSlice, Pixels};
use crate::fusion::{DepthGuidedFusion, Fusion};
use crate::io::{DiscoverOptions, FrameSource};
use crate::output::{self, AlignSummary, Parameters, PlaneFile, Summary, Timings, WriteOptions};
use crate::stack::{Backend, StackConfig, StackResult, Stacker};

/// Frames up to this size are kept between the alignment's two passes by the
/// command (src/cli/stack.rs); the branch taken decides how the quick look's
/// planes are made, so it is followed here too.
const KEEP_FRAME_BYTES: usize = 1 << 20;
/// The command keeps a sweep for `--fusion depth` up to this size.
const KEEP_SWEEP_BYTES: usize = 256 << 20;

/// The options of `allfocus stack` that change its outputs; the defaults are
/// the command's.
#[derive(Debug, Clone)]
pub struct StackOptions {
    pub backend: Backend,
    pub focus: FocusParams,
    pub measure: FocusMeasure,
    /// SWING in µm; `None` = 1 µm per plane.
    pub swing_um: Option<f32>,
    pub descending: bool,
    pub align: AlignOptions,
    pub crop: bool,
    pub depth_filter: DepthFilter,
    pub depth_params: DepthFilterParams,
    pub fusion: Fusion,
}

impl Default for StackOptions {
    fn default() -> Self {
        StackOptions {
            backend: Backend::Auto,
            focus: FocusParams::default(),
            measure: FocusMeasure::default(),
            swing_um: None,
            descending: false,
            align: AlignOptions::default(),
            crop: false,
            depth_filter: DepthFilter::EdgeAware,
            depth_params: DepthFilterParams::default(),
            fusion: Fusion::Depth,
        }
    }
}

/// Where the frames came from, for `summary.json`.
#[derive(Debug, Clone, Default)]
pub struct InputInfo {
    /// The input files (empty for frames from memory).
    pub inputs: Vec<String>,
    /// One label per frame in input order (a file, `FILE page P`, `frame I`).
    pub labels: Vec<String>,
    pub skipped: Vec<String>,
    pub series: Vec<String>,
}

/// A stacked sweep: the result, its alignment and its summary.
#[derive(Debug, Clone)]
pub struct Stacked {
    pub result: StackResult,
    /// The alignment written as `align.json` (when the frames were warped,
    /// or with `--align on`).
    pub alignment: Option<Alignment>,
    /// `summary.json`; `outputs` lists the files [`Stacked::save`] writes.
    pub summary: Summary,
    /// What the input's file says about the plane step and pixel size.
    pub metadata: crate::io::StackMetadata,
}

impl Stacked {
    /// Writes every output of `allfocus stack` into `out` through
    /// [`output::write_stack`]; updates the summary's encode time and total.
    pub fn save(&mut self, out: &Path) -> Result<Vec<PathBuf>> {
        let mut summary = self.summary.clone();
        // `write_stack` adds its time to the total of the stacking.
        summary.timings.total_s -= summary.timings.encode_s;
        summary.timings.encode_s = 0.0;
        let (summary, files) = output::write_stack(
            out,
            &self.result,
            self.alignment.as_ref(),
            summary,
            WriteOptions::default(),
        )?;
        self.summary = summary;
        Ok(files)
    }
}

/// `cpu` / `gpu` / `auto`, as in `summary.json`.
pub fn backend_name(b: Backend) -> &'static str {
    match b {
        Backend::Auto => "auto",
        Backend::Cpu => "cpu",
        Backend::Gpu => "gpu",
    }
}

/// The frames of a sweep, owned (decoded from files) or borrowed (a caller's
/// buffers, e.g. numpy arrays).
#[derive(Clone, Copy)]
pub enum Frames<'a> {
    Owned(&'a [Frame]),
    Views(&'a [FrameView<'a>]),
}

impl<'a> Frames<'a> {
    pub fn len(&self) -> usize {
        match self {
            Frames::Owned(f) => f.len(),
            Frames::Views(v) => v.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn view(&self, i: usize) -> FrameView<'a> {
        match *self {
            Frames::Owned(f) => f[i].view(),
            Frames::Views(v) => v[i],
        }
    }

    /// Frame `i` as an owned frame (for [`align::reduce`]): itself, or a copy
    /// into `scratch`, whose buffer is reused.
    fn owned<'s>(&self, i: usize, scratch: &'s mut Option<Frame>) -> &'s Frame
    where
        'a: 's,
    {
        match *self {
            Frames::Owned(f) => &f[i],
            Frames::Views(v) => copy_into(scratch, v[i]),
        }
    }
}

/// Copies `v` into `scratch`, reusing its buffer when it fits.
fn copy_into<'s>(scratch: &'s mut Option<Frame>, v: FrameView<'_>) -> &'s Frame {
    let fits = scratch.as_ref().is_some_and(|f| {
        (f.width(), f.height(), f.format()) == (v.width(), v.height(), v.format())
    });
    if !fits {
        *scratch = Some(v.to_frame());
        return scratch.as_ref().expect("just set");
    }
    let f = scratch.as_mut().expect("fits");
    match (f.pixels_mut(), v.pixels()) {
        (Pixels::Gray8(d), PixelSlice::Gray8(s)) | (Pixels::Rgb8(d), PixelSlice::Rgb8(s)) => {
            d.copy_from_slice(s)
        }
        (Pixels::Gray16(d), PixelSlice::Gray16(s)) => d.copy_from_slice(s),
        _ => unreachable!("same format"),
    }
    scratch.as_ref().expect("fits")
}

/// Checks the options that can be checked before any frame.
pub fn check_options(opts: &StackOptions) -> Result<()> {
    if let Some(s) = opts.swing_um {
        if !(s.is_finite() && s > 0.0) {
            return Err(Error::InvalidParameter(format!(
                "swing must be a positive number of µm, got {s}"
            )));
        }
    }
    opts.measure.validate(&opts.focus, PixelFormat::Gray8)
}

/// The warp tables of plane `plane` from frame `f` into `out`'s geometry.
fn plane_tables(
    a: &Alignment,
    plane: usize,
    f: FrameView<'_>,
    out: &Frame,
) -> Result<align::warp::Tables> {
    align::warp::Tables::new(
        &a.transform(plane),
        align::warp::WarpParams {
            width: out.width(),
            height: out.height(),
            src_width: f.width(),
            src_height: f.height(),
        },
    )
}

/// Stacks `frames` (input order; plane k = k-th frame, or N−1−k with
/// `descending`) as `allfocus stack` does, on a new stacker.
pub fn stack_frames(frames: Frames<'_>, info: InputInfo, opts: &StackOptions) -> Result<Stacked> {
    stack_frames_with(frames, info, opts, &mut |config| {
        Stacker::new(config, opts.backend)
    })
}

/// [`stack_frames`] with the stacker `make` returns for the sweep's
/// configuration.
pub fn stack_frames_with(
    frames: Frames<'_>,
    info: InputInfo,
    opts: &StackOptions,
    make: &mut dyn FnMut(StackConfig) -> Result<Stacker>,
) -> Result<Stacked> {
    let start = Instant::now();
    check_options(opts)?;
    let n = frames.len();
    if n == 0 {
        return Err(Error::EmptyStack);
    }
    let first = frames.view(0);
    for i in 1..n {
        let f = frames.view(i);
        if (f.width(), f.height()) != (first.width(), first.height()) {
            return Err(Error::SizeMismatch {
                want_w: first.width(),
                want_h: first.height(),
                got_w: f.width(),
                got_h: f.height(),
            });
        }
        if f.format() != first.format() {
            return Err(Error::FormatMismatch {
                want: first.format(),
                got: f.format(),
            });
        }
    }
    let plane_of = |i: usize| if opts.descending { n - 1 - i } else { i };
    let swing_um = opts.swing_um.unwrap_or(n as f32);
    let frame_bytes =
        first.width() as usize * first.height() as usize * first.format().bytes_per_pixel();

    let mut compute = Duration::ZERO;
    let t = Instant::now();
    let config = StackConfig::new(first.width(), first.height(), first.format(), n)
        .with_swing(swing_um)
        .with_focus(opts.focus)
        .with_measure(opts.measure);
    let mut stacker = make(config)?;
    let setup = t.elapsed();
    let choice = stacker.backend().clone();

    // Pass 1, as in the command.
    let mode = align::effective_mode(opts.align.mode, n, config.width, config.height);
    let estimating = mode != AlignMode::None;
    let exposure = opts.align.exposure && n >= 2;
    let push_now = mode != AlignMode::On && !exposure;
    let mut speculate = true;
    let reduction = align::reduction_for(config.width, config.height);
    let quick_reduction = align::quick_reduction_for(config.width, config.height);
    let keep = ((estimating || exposure) && frame_bytes <= KEEP_FRAME_BYTES)
        || (opts.fusion == Fusion::Depth && n.saturating_mul(frame_bytes) <= KEEP_SWEEP_BYTES);
    let mut reduced = Vec::new();
    let mut quick = Vec::new();
    let mut align_time = Duration::ZERO;
    let mut scratch = None;
    for i in 0..n {
        if estimating || exposure {
            let t = Instant::now();
            let r = (!keep).then(|| align::reduce(frames.owned(i, &mut scratch), reduction));
            if mode == AlignMode::Auto {
                quick.push(match &r {
                    Some(r) => r.block_reduced(quick_reduction / reduction),
                    None => align::reduce(frames.owned(i, &mut scratch), quick_reduction),
                });
                if i == 1
                    && align::quick_shift_of(
                        &quick[0],
                        &quick[1],
                        quick_reduction,
                        config.width,
                        config.height,
                        opts.align.model,
                    ) >= align::PAIR_DEADBAND_PX
                {
                    speculate = false;
                }
            }
            reduced.extend(r);
            align_time += t.elapsed();
        }
        if push_now && speculate {
            let t = Instant::now();
            stacker.push(frames.view(i), plane_of(i))?;
            compute += t.elapsed();
        }
    }
    drop(scratch);
    let mut quick_shift = None;
    let mut return_unaligned = false;
    if mode == AlignMode::Auto {
        let t = Instant::now();
        let shift = align::quick_pair_shift(
            &quick,
            quick_reduction,
            config.width,
            config.height,
            opts.align.model,
        );
        drop(quick);
        align_time += t.elapsed();
        quick_shift = Some(shift);
    }
    let still = quick_shift.is_some_and(|s| s < align::PAIR_DEADBAND_PX);
    let mut alignment = if estimating && !still {
        let t = Instant::now();
        if keep {
            reduced = (0..n)
                .into_par_iter()
                .map_init(
                    || None,
                    |scratch, i| align::reduce(frames.owned(i, scratch), reduction),
                )
                .collect();
        }
        let estimated = align::estimate(
            &reduced,
            &plane_of,
            config.width,
            config.height,
            reduction,
            &opts.align,
        );
        align_time += t.elapsed();
        let a = match estimated {
            Ok(a) => a,
            Err(Error::InvalidParameter(why)) if mode == AlignMode::Auto => {
                log::warn!("{why}: stacked without alignment");
                return_unaligned = true;
                Alignment::still(config.width, config.height, n, &plane_of)
            }
            Err(e) => return Err(e),
        };
        for p in a.planes.iter().filter(|p| p.failure.is_some()) {
            log::warn!(
                "plane {} could not be aligned ({}): it takes its neighbour's transform",
                p.plane,
                p.failure.as_deref().unwrap_or_default()
            );
        }
        Some(a)
    } else {
        None
    };
    let warped = !return_unaligned
        && alignment
            .as_ref()
            .is_some_and(|a| mode == AlignMode::On || a.moves());
    let estimated = alignment.is_some();
    let luts = if exposure {
        let t = Instant::now();
        if reduced.is_empty() {
            reduced = (0..n)
                .into_par_iter()
                .map_init(
                    || None,
                    |scratch, i| align::reduce(frames.owned(i, scratch), reduction),
                )
                .collect();
        }
        let (luts, failed) = align::exposure::match_stack(
            &reduced,
            &mut alignment,
            warped,
            &plane_of,
            opts.align.reference,
            (config.width, config.height),
            reduction,
            config.format,
        )?;
        for k in failed {
            log::warn!("plane {k}: its brightness could not be matched to the reference's");
        }
        align_time += t.elapsed();
        Some(luts)
    } else {
        None
    };
    drop(reduced);
    // The corrected and warped frames, for the fusion (the command keeps
    // them when small, else makes them again: the same pixels). The warp
    // runs here for either backend (the GPU's in-stream warp gives the same
    // pixels and coverage).
    let mut warped_frames: Vec<Frame> = Vec::new();
    if warped || luts.is_some() {
        if push_now && stacker.planes_pushed() > 0 {
            let t = Instant::now();
            stacker.finish()?;
            compute += t.elapsed();
        }
        for i in 0..n {
            let k = plane_of(i);
            let t = Instant::now();
            let mut corrected = None;
            let src = match &luts {
                Some(l) => {
                    let mut f = frames.view(i).to_frame();
                    l[k].apply(&mut f);
                    corrected.insert(f).view()
                }
                None => frames.view(i),
            };
            let out = match alignment.as_ref().filter(|_| warped) {
                Some(a) => {
                    let mut out = Frame::zeros(config.width, config.height, config.format)?;
                    let tables = plane_tables(a, k, src, &out)?;
                    align::warp::warp_into(src, &tables, &mut out)?;
                    align_time += t.elapsed();
                    let t = Instant::now();
                    stacker.push_prewarped(&out, k, &tables)?;
                    compute += t.elapsed();
                    out
                }
                None => {
                    align_time += t.elapsed();
                    let t = Instant::now();
                    stacker.push(src, k)?;
                    compute += t.elapsed();
                    corrected.take().expect("corrected")
                }
            };
            if opts.fusion == Fusion::Depth {
                warped_frames.push(out);
            }
        }
    }
    let t = Instant::now();
    let mut result = stacker.finish()?;
    compute += t.elapsed();

    let t = Instant::now();
    if opts.depth_filter != DepthFilter::None {
        result.regularize_depth(&opts.depth_params)?;
    }
    let depth_time = t.elapsed();
    let mut fusion_time = Duration::ZERO;
    if opts.fusion == Fusion::Depth {
        let t = Instant::now();
        let mut fusion = DepthGuidedFusion::new(&result, result.best_depth_um())?;
        for i in 0..n {
            match warped_frames.get(i) {
                Some(f) => fusion.push(f, plane_of(i))?,
                None => fusion.push(frames.view(i), plane_of(i))?,
            }
        }
        result.aif = fusion.finish()?;
        fusion_time = t.elapsed();
    }
    drop(warped_frames);
    let crop = match (&alignment, opts.crop) {
        (Some(a), true) if warped => {
            let rect = a.common_rect;
            if rect[2] == 0 || rect[3] == 0 {
                return Err(Error::InvalidParameter(
                    "crop: no rectangle is covered by every plane".into(),
                ));
            }
            Some(rect)
        }
        _ => None,
    };
    let result = match crop {
        Some(rect) => align::crop_result(&result, rect)?,
        None => result,
    };
    let align_json = alignment
        .clone()
        .filter(|_| warped || mode == AlignMode::On || exposure);

    let mut plane_files: Vec<PlaneFile> = (0..n)
        .map(|i| PlaneFile {
            plane: plane_of(i),
            file: info
                .labels
                .get(i)
                .cloned()
                .unwrap_or_else(|| format!("frame {i}")),
        })
        .collect();
    plane_files.sort_by_key(|p| p.plane);
    let summary = Summary {
        width: result.width,
        height: result.height,
        planes: n,
        format: result.aif.format(),
        backend: backend_name(choice.backend),
        adapter: choice.adapter.clone(),
        backend_reason: choice.reason.clone(),
        parameters: Parameters {
            measure: opts.measure,
            dispersion_radius: opts.focus.dispersion_radius,
            area_radius: opts.focus.area_radius,
            swing_um,
            plane_um: config.plane_um(),
            descending: opts.descending,
            depth_filter: opts.depth_filter,
            depth_filter_params: (opts.depth_filter != DepthFilter::None)
                .then_some(opts.depth_params),
            fusion: opts.fusion,
        },
        alignment: AlignSummary {
            mode: opts.align.mode,
            model: opts.align.model,
            reference_requested: opts.align.reference,
            exposure: opts.align.exposure,
            crop_requested: opts.crop,
            reference: alignment.as_ref().map(|a| a.reference),
            estimated,
            quick_pair_shift_px: quick_shift,
            warped,
            max_corner_shift_px: alignment
                .as_ref()
                .filter(|_| estimated)
                .map(|a| a.max_corner_shift_px),
            failed_planes: alignment
                .iter()
                .flat_map(|a| a.planes.iter().filter(|p| p.failure.is_some()))
                .map(|p| p.plane)
                .collect(),
            crop,
        },
        timings: Timings {
            align_s: align_time.as_secs_f64(),
            setup_s: setup.as_secs_f64(),
            decode_s: 0.0,
            compute_s: compute.as_secs_f64(),
            depth_s: depth_time.as_secs_f64(),
            fusion_s: fusion_time.as_secs_f64(),
            encode_s: 0.0,
            total_s: start.elapsed().as_secs_f64(),
        },
        inputs: info.inputs,
        plane_files,
        skipped: info.skipped,
        series: info.series,
        outputs: Vec::new(),
    };
    let mut stacked = Stacked {
        result,
        alignment: align_json,
        summary,
        metadata: Default::default(),
    };
    stacked.summary.outputs = output_names(&stacked);
    Ok(stacked)
}

/// The files [`Stacked::save`] writes, in `summary.json`'s order.
pub fn output_names(s: &Stacked) -> Vec<String> {
    let mut names: Vec<String> = output::image_jobs(&s.result)
        .map(|jobs| jobs.iter().map(|j| j.name.to_string()).collect())
        .unwrap_or_default();
    if s.alignment.is_some() {
        names.push(output::ALIGN_JSON.to_string());
    }
    names.push(output::SUMMARY_JSON.to_string());
    names
}

/// The frames of `inputs` (files, a folder, a multi-page TIFF), decoded, and
/// where they came from, as `allfocus stack` reads them.
pub fn load_inputs(
    inputs: &[PathBuf],
    discovery: &DiscoverOptions,
) -> Result<(Vec<Frame>, InputInfo)> {
    let mut source = FrameSource::open_with(inputs, discovery)?;
    let n = source.len();
    let labels: Vec<String> = (0..n).map(|i| source.label(i)).collect();
    let mut frames = Vec::with_capacity(n);
    for _ in 0..n {
        match source.next() {
            Some(f) => frames.push(f?),
            None => return Err(Error::EmptyStack),
        }
    }
    let info = InputInfo {
        inputs: source
            .inputs()
            .iter()
            .map(|p| p.display().to_string())
            .collect(),
        labels,
        skipped: source
            .discoveries()
            .iter()
            .flat_map(|d| d.skipped.iter().map(|p| p.display().to_string()))
            .collect(),
        series: source
            .discoveries()
            .iter()
            .filter_map(|d| d.pattern())
            .collect(),
    };
    Ok((frames, info))
}

/// Ends a sweep pushed frame by frame (the Python `Stacker`): finishes it,
/// regularises the depth and, with `Fusion::Depth`, fuses the `kept` frames
/// (frame, plane) again, as [`stack_frames`] does without alignment.
pub fn finish_streamed(
    stacker: &mut Stacker,
    opts: &StackOptions,
    kept: Vec<(Frame, usize)>,
) -> Result<Stacked> {
    let start = Instant::now();
    let config = *stacker.config();
    let choice = stacker.backend().clone();
    let mut result = stacker.finish()?;
    let compute = start.elapsed();
    let t = Instant::now();
    if opts.depth_filter != DepthFilter::None {
        result.regularize_depth(&opts.depth_params)?;
    }
    let depth_time = t.elapsed();
    let t = Instant::now();
    if opts.fusion == Fusion::Depth {
        let mut fusion = DepthGuidedFusion::new(&result, result.best_depth_um())?;
        for (f, plane) in &kept {
            fusion.push(f, *plane)?;
        }
        result.aif = fusion.finish()?;
    }
    let fusion_time = t.elapsed();
    let summary = Summary {
        width: result.width,
        height: result.height,
        planes: config.planes,
        format: result.aif.format(),
        backend: backend_name(choice.backend),
        adapter: choice.adapter.clone(),
        backend_reason: choice.reason.clone(),
        parameters: Parameters {
            measure: opts.measure,
            dispersion_radius: opts.focus.dispersion_radius,
            area_radius: opts.focus.area_radius,
            swing_um: config.swing_um,
            plane_um: config.plane_um(),
            descending: opts.descending,
            depth_filter: opts.depth_filter,
            depth_filter_params: (opts.depth_filter != DepthFilter::None)
                .then_some(opts.depth_params),
            fusion: opts.fusion,
        },
        alignment: AlignSummary {
            mode: AlignMode::None,
            model: opts.align.model,
            reference_requested: None,
            exposure: false,
            crop_requested: false,
            reference: None,
            estimated: false,
            quick_pair_shift_px: None,
            warped: false,
            max_corner_shift_px: None,
            failed_planes: Vec::new(),
            crop: None,
        },
        timings: Timings {
            align_s: 0.0,
            setup_s: 0.0,
            decode_s: 0.0,
            compute_s: compute.as_secs_f64(),
            depth_s: depth_time.as_secs_f64(),
            fusion_s: fusion_time.as_secs_f64(),
            encode_s: 0.0,
            total_s: start.elapsed().as_secs_f64(),
        },
        inputs: Vec::new(),
        plane_files: Vec::new(),
        skipped: Vec::new(),
        series: Vec::new(),
        outputs: Vec::new(),
    };
    let mut stacked = Stacked {
        result,
        alignment: None,
        summary,
        metadata: Default::default(),
    };
    stacked.summary.outputs = output_names(&stacked);
    Ok(stacked)
}
