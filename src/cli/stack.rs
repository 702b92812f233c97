//! `allfocus stack`: one sweep from image files, a directory or a multi-page
//! TIFF, written as AIF, HEIGHT, plane index, depth, confidence and a JSON
//! summary. All outputs are written under temporary names and renamed into
//! place together at the end, so a failed run leaves none of them behind.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use allfocus::align::{self, AlignMode, AlignModel, AlignOptions};
use allfocus::depth::{DepthFilter, DepthFilterParams};
use allfocus::focus::FocusMeasure;
use allfocus::fusion::{DepthGuidedFusion, Fusion};
use allfocus::io::{DiscoverOptions, FrameSource};
use allfocus::output::{self, WriteOptions};
use allfocus::{
    Backend, Error, FocusParams, Frame, PixelFormat, StackConfig, StackResult, Stacker,
};
use anyhow::{bail, Result};
use rayon::prelude::*;

use super::{backend_name, BackendArg, Progress};

/// `summary.json`'s schema lives in the library ([`allfocus::output`]), with
/// the names of the output files.
pub use allfocus::output::Summary;
use allfocus::output::{AlignSummary, Parameters, PlaneFile, Timings};

/// Frames up to this size are kept between the alignment's two passes; larger
/// ones are decoded again (their reduced planes stay at most 1 MB each).
const KEEP_FRAME_BYTES: usize = 1 << 20;
/// With `--fusion depth`, a sweep's frames are kept for the fusion's second
/// pass while all of them together take at most this; a larger sweep is
/// decoded (and warped) again, so that memory stays flat in N.
const KEEP_SWEEP_BYTES: usize = 256 << 20;

fn frame_bytes(f: &Frame) -> usize {
    f.width() as usize * f.height() as usize * f.format().bytes_per_pixel()
}

#[derive(Debug, clap::Args)]
pub struct StackArgs {
    /// Frames: image files (plane k = k-th file), one directory (its png, jpg,
    /// jpeg, tif and tiff files in natural name order) or one multi-page TIFF.
    #[arg(value_name = "INPUT")]
    pub inputs: Vec<std::path::PathBuf>,
    /// Output directory (created if missing).
    #[arg(long, short, value_name = "DIR")]
    pub out: PathBuf,
    #[command(flatten)]
    pub flags: StackFlags,
}

/// The stacking options of `stack`, shared with `batch`.
#[derive(Debug, Clone, clap::Args)]
pub struct StackFlags {
    #[arg(long, value_enum, default_value_t = BackendArg::Auto)]
    pub backend: BackendArg,
    /// IQM dispersion radius r (paper A Eq. 1: 3×3 differences at r = 1).
    #[arg(long, short = 'r', value_name = "R", default_value_t = 1)]
    pub dispersion_radius: u32,
    /// Area radius a of the focus measure: a (2a+1)² area. The default 7
    /// (15×15) was chosen by measurement; paper A's 5×5 area is a = 2.
    #[arg(long, short = 'a', value_name = "A", default_value_t = 7)]
    pub area_radius: u32,
    /// Focus measure: iqm (paper A Eq. 1), mlap (sum-modified-Laplacian),
    /// tenengrad (Sobel) or variance (grey-level variance).
    #[arg(long, value_name = "M", default_value = "iqm")]
    pub measure: FocusMeasure,
    /// SWING, the focal range of the sweep in µm [default: 1 µm per plane].
    #[arg(long, value_name = "UM", allow_hyphen_values = true)]
    pub swing: Option<f32>,
    /// The first input is the top plane (k = N−1), as in a down-sweep.
    #[arg(long)]
    pub descending: bool,
    /// A folder's every image is a plane (natural name order), not only its
    /// numbered series (`img1 … img30`; other images are skipped with a
    /// warning).
    #[arg(long)]
    pub all_files: bool,
    /// The numbered series to take from a folder that holds several (e.g.
    /// two channels): the part of the names before the number.
    #[arg(long, value_name = "PREFIX")]
    pub series: Option<String>,
    /// Gaps in a folder's numbering (1..30 without 17) are an error, not a
    /// warning.
    #[arg(long)]
    pub strict: bool,
    /// Align the frames before stacking (focus breathing, drift, rotation):
    /// auto estimates and warps only if some plane moves a corner by 0.5 px
    /// or more (frames of at least 64×64 px); on always warps; none does
    /// neither.
    #[arg(long, value_name = "MODE", default_value = "auto")]
    pub align: AlignMode,
    /// What the alignment may find: translation, similarity (shift,
    /// rotation, scale) or affine.
    #[arg(long, value_name = "MODEL", default_value = "similarity")]
    pub align_model: AlignModel,
    /// The plane k the others are aligned to [default: the middle, N/2].
    #[arg(long, value_name = "K")]
    pub align_reference: Option<usize>,
    /// Writes only the rectangle that every aligned plane covers (recorded
    /// in summary.json and align.json; coordinates stay the reference's).
    #[arg(long)]
    pub crop: bool,
    /// Matches every frame's brightness (gain and offset) to the reference
    /// plane's before stacking, for light that flickers or drifts over the
    /// sweep (recorded in align.json).
    #[arg(long)]
    pub align_exposure: bool,
    /// How depth.tif is regularised: edge-aware fills texture-less areas
    /// from trusted neighbours along the AIF and keeps edges (depth_raw.tif,
    /// mask.png and depth_color.png beside it); none writes the paper's
    /// per-pixel depth as depth.tif.
    #[arg(long, value_name = "FILTER", value_enum, default_value_t = DepthFilter::EdgeAware)]
    pub depth_filter: DepthFilter,
    /// Halo suppression of the depth filter: pixels whose AIF gradient is
    /// under half the strongest within PX lend no weight (0 = off).
    #[arg(long, value_name = "PX", default_value_t = DepthFilterParams::default().halo_radius_px)]
    pub halo_radius: u32,
    /// How the AIF is made: depth blends the two planes around the
    /// regularised depth (a second pass over the frames); select is paper
    /// A's per-pixel choice of the sharpest plane (exact between CPU and
    /// GPU).
    #[arg(long, value_name = "MODE", value_enum, default_value_t = Fusion::Depth)]
    pub fusion: Fusion,
    /// The GPU adapter of --backend gpu and auto: one whose name holds NAME,
    /// case-insensitively (`allfocus info` lists them).
    #[arg(long, value_name = "NAME")]
    pub adapter: Option<String>,
}

impl StackFlags {
    pub fn options(&self) -> StackOptions {
        StackOptions {
            backend: self.backend,
            focus: FocusParams {
                dispersion_radius: self.dispersion_radius,
                area_radius: self.area_radius,
            },
            measure: self.measure,
            swing_um: self.swing,
            descending: self.descending,
            discovery: DiscoverOptions {
                all_files: self.all_files,
                series: self.series.clone(),
                strict: self.strict,
            },
            align: AlignOptions {
                mode: self.align,
                model: self.align_model,
                reference: self.align_reference,
                exposure: self.align_exposure,
            },
            crop: self.crop,
            depth_filter: self.depth_filter,
            depth_params: DepthFilterParams {
                halo_radius_px: self.halo_radius,
                ..Default::default()
            },
            fusion: self.fusion,
        }
    }
}

/// How to stack, shared by `stack` and `demo`.
#[derive(Debug, Clone)]
pub struct StackOptions {
    pub backend: Backend,
    pub focus: FocusParams,
    pub measure: FocusMeasure,
    /// SWING in µm; `None` = 1 µm per plane.
    pub swing_um: Option<f32>,
    pub descending: bool,
    /// Which images of a folder input are its planes.
    pub discovery: DiscoverOptions,
    /// Whether and how the frames are aligned.
    pub align: AlignOptions,
    /// Writes only the rectangle every aligned plane covers.
    pub crop: bool,
    /// How the depth is regularised, and with what.
    pub depth_filter: DepthFilter,
    pub depth_params: DepthFilterParams,
    /// How the AIF is made.
    pub fusion: Fusion,
}

/// What a successful run produced.
pub struct Stacked {
    pub result: StackResult,
    pub summary: Summary,
    /// The output files, in the output directory.
    pub files: Vec<PathBuf>,
    /// The stacker and the frame source, kept so that the caller decides
    /// when their memory goes back (see [`run`]) or reuses the stacker.
    engine: (Stacker, FrameSource),
}

impl Stacked {
    /// The stacker, reset and ready for another sweep of the same
    /// configuration, and the result, whose buffers that sweep can reuse.
    pub fn into_parts(self) -> (Stacker, StackResult) {
        (self.engine.0, self.result)
    }
}

pub fn run(args: StackArgs) -> Result<()> {
    if args.inputs.is_empty() {
        bail!("no input given: pass image files, a directory or a multi-page TIFF");
    }
    let mut opts = args.flags.options();
    let inputs = match simulated_stack(&args.inputs)? {
        Some((frames, truth)) => {
            // A folder `allfocus simulate` wrote: its frames only, in the
            // sweep's direction, over its SWING unless one was given.
            opts.descending ^= truth.direction == allfocus::sim::Direction::Down;
            opts.swing_um = opts.swing_um.or(Some(truth.swing_um as f32));
            frames
        }
        None => args.inputs.clone(),
    };
    // An ImageJ or OME-TIFF z-stack's plane step gives SWING unless one was given.
    opts.swing_um = opts.swing_um.or(allfocus::io::metadata_swing_um(&inputs)?);
    let done = stack_to_dir(&inputs, &args.out, &opts)?;
    let s = &done.summary;
    say!(
        "stacked {} planes of {}x{} {} on {}{} ({})",
        s.planes,
        s.width,
        s.height,
        format_name(s.format),
        s.backend,
        s.adapter
            .as_deref()
            .map(|a| format!(" [{a}]"))
            .unwrap_or_default(),
        s.backend_reason
    );
    say!(
        "time {:.3} s: setup {:.3} s, decode {:.3} s, compute {:.3} s, encode {:.3} s",
        s.timings.total_s,
        s.timings.setup_s,
        s.timings.decode_s,
        s.timings.compute_s,
        s.timings.encode_s
    );
    for f in &done.files {
        say!("wrote {}", f.display());
    }
    // The process ends next: its buffers go back with the address space,
    // faster than one by one (each free of a touched buffer interrupts every
    // core to flush its TLB: 1 ms at 512²).
    std::mem::forget(done);
    Ok(())
}

pub use allfocus::sim::simulated_stack;

pub fn format_name(f: PixelFormat) -> &'static str {
    match f {
        PixelFormat::Gray8 => "gray8",
        PixelFormat::Gray16 => "gray16",
        PixelFormat::Rgb8 => "rgb8",
    }
}

/// Checks what can be checked before reading any frame.
pub fn check_options(opts: &StackOptions, out: &Path) -> Result<()> {
    if let Some(s) = opts.swing_um {
        if !(s.is_finite() && s > 0.0) {
            bail!("--swing must be a positive number of µm, got {s}");
        }
    }
    // Radius ranges; the overflow check for the real format comes later.
    opts.measure.validate(&opts.focus, PixelFormat::Gray8)?;
    if out.exists() && !out.is_dir() {
        bail!("--out {}: exists and is not a directory", out.display());
    }
    Ok(())
}

/// Adds the frame's name to errors that do not already carry a path.
fn frame_error(e: Error, label: &str) -> anyhow::Error {
    match e {
        Error::Decode { .. } | Error::Unsupported { .. } | Error::Io { .. } => e.into(),
        _ => anyhow::Error::new(e).context(label.to_string()),
    }
}

/// Makes the stacker of a sweep from its configuration, maybe with the
/// result of an earlier sweep of the same configuration to finish into (its
/// buffers are reused).
pub type MakeStacker<'a> =
    &'a (dyn Fn(StackConfig) -> allfocus::Result<(Stacker, Option<StackResult>)> + Sync);

/// How [`stack_to_dir_with`] runs, beyond the stacking options; `batch` uses
/// it to share one backend between many stacks.
#[derive(Clone, Copy, Default)]
pub struct Pipeline<'a> {
    /// A progress bar for this stack (shown only when stderr is a terminal).
    pub progress: bool,
    /// Frames decoded ahead at most; `None` = [`FrameSource`]'s default.
    pub window: Option<usize>,
    /// Makes the stacker; `None` = `Stacker::new(config, opts.backend)`.
    pub stacker: Option<MakeStacker<'a>>,
    /// Replaces the backend's reason in `summary.json` (a choice made once
    /// for a whole batch).
    pub backend_reason: Option<&'a str>,
    /// Encodes the outputs one after the other on the calling thread rather
    /// than in parallel on the rayon pool, so that waiting for the disk
    /// (each file is synced) blocks that thread and not a core's worker.
    pub serial_encode: bool,
    /// Syncs the outputs to the disk before they are renamed into place
    /// ([`io::commit_staged`]): `batch` does, since `--resume` trusts
    /// completed outputs; a single `stack`, like other image tools, does not.
    pub sync: bool,
    /// Prints the discovery's warnings (skipped files, gaps) and the
    /// `N planes: first … last` line as soon as the inputs are
    /// listed (`stack`); `batch` reports them in its report instead.
    pub announce: bool,
}

/// Stacks `inputs` and writes every output into `out`.
pub fn stack_to_dir(inputs: &[PathBuf], out: &Path, opts: &StackOptions) -> Result<Stacked> {
    let pipeline = Pipeline {
        progress: true,
        announce: true,
        ..Pipeline::default()
    };
    stack_to_dir_with(inputs, out, opts, &pipeline)
}

/// [`stack_to_dir`] with the [`Pipeline`]'s settings.
pub fn stack_to_dir_with(
    inputs: &[PathBuf],
    out: &Path,
    opts: &StackOptions,
    pipeline: &Pipeline,
) -> Result<Stacked> {
    let start = Instant::now();
    check_options(opts, out)?;
    let mut source = FrameSource::open_with(inputs, &opts.discovery)?;
    if let Some(window) = pipeline.window {
        source = source.with_window(window);
    }
    let n = source.len();
    let labels: Vec<String> = (0..n).map(|i| source.label(i)).collect();
    let plane_of = |i: usize| if opts.descending { n - 1 - i } else { i };
    if pipeline.announce {
        announce(&source, &labels);
    }
    let mut plane_files: Vec<PlaneFile> = labels
        .iter()
        .enumerate()
        .map(|(i, label)| PlaneFile {
            plane: plane_of(i),
            file: label.clone(),
        })
        .collect();
    plane_files.sort_by_key(|p| p.plane);
    for p in &plane_files {
        log::info!("plane {}: {}", p.plane, p.file);
    }
    // Outputs beside the inputs would become frames of the next run.
    if let Ok(o) = out.canonicalize() {
        // Each folder once: a stack's frames mostly share one.
        let mut folders: Vec<&Path> = source
            .inputs()
            .iter()
            .map(|p| p.parent().filter(|d| !d.as_os_str().is_empty()))
            .map(|d| d.unwrap_or(Path::new(".")))
            .collect();
        folders.sort();
        folders.dedup();
        if folders
            .iter()
            .any(|d| d.canonicalize().ok().as_ref() == Some(&o))
        {
            bail!(
                "--out {} holds input frames: choose another directory",
                out.display()
            );
        }
    }
    let swing_um = opts.swing_um.unwrap_or(n as f32);

    let mut decode = Duration::ZERO;
    let mut compute = Duration::ZERO;
    let mut progress = pipeline.progress.then(|| Progress::new(n, "stacking"));
    let next_frame =
        |source: &mut FrameSource, label: &str, decode: &mut Duration| -> Result<Frame> {
            let t = Instant::now();
            let frame = match source.next() {
                Some(f) => f.map_err(|e| frame_error(e, label))?,
                None => bail!("{label}: frame missing from the input"),
            };
            *decode += t.elapsed();
            Ok(frame)
        };

    // A second pass over the planes in input order: the kept frames, or
    // every frame decoded again.
    type Each<'e> = dyn FnMut(usize, &str, &mut Frame) -> Result<()> + 'e;
    let planes_again = |kept_frames: &mut Vec<Frame>,
                        decode: &mut Duration,
                        what: &str,
                        each: &mut Each|
     -> Result<()> {
        let mut again = if kept_frames.is_empty() {
            Some(FrameSource::open_with(inputs, &opts.discovery)?)
        } else {
            None
        };
        let mut progress = pipeline.progress.then(|| Progress::new(n, what));
        for (i, label) in labels.iter().enumerate() {
            let mut decoded;
            let f = match again.as_mut() {
                Some(src) => {
                    decoded = next_frame(src, label, decode)?;
                    &mut decoded
                }
                None => &mut kept_frames[i],
            };
            each(i, label, f)?;
            progress.iter_mut().for_each(Progress::inc);
        }
        Ok(())
    };
    let first = next_frame(&mut source, &labels[0], &mut decode)?;
    let t = Instant::now();
    let config = StackConfig::new(first.width(), first.height(), first.format(), n)
        .with_swing(swing_um)
        .with_focus(opts.focus)
        .with_measure(opts.measure);
    let (mut stacker, kept) = match pipeline.stacker {
        Some(make) => make(config)?,
        None => (Stacker::new(config, opts.backend)?, None),
    };
    let setup = t.elapsed();
    let mut choice = stacker.backend().clone();
    if let Some(reason) = pipeline.backend_reason {
        choice.reason = reason.to_string();
    }
    log::info!(
        "backend: {}{} ({})",
        backend_name(choice.backend),
        choice
            .adapter
            .as_deref()
            .map(|a| format!(" [{a}]"))
            .unwrap_or_default(),
        choice.reason
    );

    // Pass 1: every frame decoded once. With alignment, each leaves a reduced
    // grey plane for the estimation (and, when small, itself for pass 2);
    // without alignment, or with `auto` (which warps only if the planes
    // move), frames are pushed as they come.
    let mode = align::effective_mode(opts.align.mode, n, config.width, config.height);
    let estimating = mode != AlignMode::None;
    // Frames whose brightness is matched wait for the reference's.
    let exposure = opts.align.exposure && n >= 2;
    let push_now = mode != AlignMode::On && !exposure;
    // Whether the frames are still pushed as they come (`auto` stops once
    // its first pair moves).
    let mut speculate = true;
    let reduction = align::reduction_for(config.width, config.height);
    let quick_reduction = align::quick_reduction_for(config.width, config.height);
    let keep = ((estimating || exposure) && frame_bytes(&first) <= KEEP_FRAME_BYTES)
        || (opts.fusion == Fusion::Depth
            && n.saturating_mul(frame_bytes(&first)) <= KEEP_SWEEP_BYTES);
    let mut reduced = Vec::new();
    let mut quick = Vec::new();
    let mut kept_frames = Vec::new();
    let mut align_time = Duration::ZERO;
    let mut frame = Some(first);
    for (i, label) in labels.iter().enumerate() {
        let f = match frame.take() {
            Some(f) => f,
            None => next_frame(&mut source, label, &mut decode)?,
        };
        if (f.width(), f.height()) != (config.width, config.height) {
            return Err(frame_error(
                Error::SizeMismatch {
                    want_w: config.width,
                    want_h: config.height,
                    got_w: f.width(),
                    got_h: f.height(),
                },
                label,
            ));
        }
        if estimating || exposure {
            // `auto` first takes a quick look at small planes. The
            // estimation's planes are made here from frames that are not
            // kept, and only when needed from kept ones: most stacks `auto`
            // sees do not move.
            let t = Instant::now();
            let r = (!keep).then(|| align::reduce(&f, reduction));
            if mode == AlignMode::Auto {
                quick.push(match &r {
                    Some(r) => r.block_reduced(quick_reduction / reduction),
                    None => align::reduce(&f, quick_reduction),
                });
                // A stack that moves at its first pair already will be
                // warped: stop pushing frames as they are.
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
            stacker
                .push(&f, plane_of(i))
                .map_err(|e| frame_error(e, label))?;
            compute += t.elapsed();
        }
        if keep {
            kept_frames.push(f);
        } else {
            source.recycle(f);
        }
        progress.iter_mut().for_each(Progress::inc);
    }
    drop(progress);
    let mut quick_shift = None;
    // `auto` could not align the stack: it goes unwarped.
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
        log::info!(
            "alignment: the quick look moves a corner by {shift:.3} px at most between neighbours"
        );
        quick_shift = Some(shift);
    }
    let still = quick_shift.is_some_and(|s| s < align::PAIR_DEADBAND_PX);
    let mut alignment = if estimating && !still {
        let t = Instant::now();
        if keep {
            reduced = kept_frames
                .par_iter()
                .map(|f| align::reduce(f, reduction))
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
            // `auto` never fails a stack it cannot align: it stacks it as
            // it is, as before alignment existed.
            Err(Error::InvalidParameter(why)) if mode == AlignMode::Auto => {
                eprintln!("warning: {why}: stacked without alignment");
                return_unaligned = true;
                align::Alignment::still(config.width, config.height, n, &plane_of)
            }
            Err(e) => return Err(e.into()),
        };
        for p in a.planes.iter().filter(|p| p.failure.is_some()) {
            eprintln!(
                "warning: plane {} could not be aligned ({}): it takes its neighbour's transform",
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
    // The brightness of every frame matched to the reference plane's, on
    // the estimation's planes seen through the transforms the warp uses.
    let luts = if exposure {
        let t = Instant::now();
        if reduced.is_empty() {
            reduced = kept_frames
                .par_iter()
                .map(|f| align::reduce(f, reduction))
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
            eprintln!(
                "warning: plane {k}: its brightness could not be matched to the reference's; it keeps its own"
            );
        }
        align_time += t.elapsed();
        Some(luts)
    } else {
        None
    };
    drop(reduced);
    // The GPU warps in the stream (`Stacker::push_warped`); the CPU warps
    // here, and kept frames become the warped ones.
    let on_gpu = stacker.backend().backend == Backend::Gpu;
    let warped_in_place = warped && keep && !on_gpu;
    if warped || luts.is_some() {
        if push_now && stacker.planes_pushed() > 0 {
            // `auto` pushed frames as they were: that sweep is dropped.
            let t = Instant::now();
            stacker.finish()?;
            compute += t.elapsed();
        }
        let mut out = Frame::zeros(config.width, config.height, config.format)?;
        planes_again(
            &mut kept_frames,
            &mut decode,
            "aligning",
            &mut |i, label, f| {
                let k = plane_of(i);
                let t = Instant::now();
                // The brightness first, then the geometry; a kept frame is
                // corrected in place, for the fusion.
                if let Some(l) = &luts {
                    l[k].apply(f);
                }
                let Some(a) = alignment.as_ref().filter(|_| warped) else {
                    align_time += t.elapsed();
                    let t = Instant::now();
                    stacker.push(&*f, k).map_err(|e| frame_error(e, label))?;
                    compute += t.elapsed();
                    return Ok(());
                };
                let tables = plane_tables(a, k, f, &out).map_err(|e| frame_error(e, label))?;
                if on_gpu {
                    // Warped on the device, in the stream.
                    align_time += t.elapsed();
                    let t = Instant::now();
                    stacker
                        .push_warped(&*f, k, &tables)
                        .map_err(|e| frame_error(e, label))?;
                    compute += t.elapsed();
                    return Ok(());
                }
                align::warp::warp_into(&*f, &tables, &mut out)
                    .map_err(|e| frame_error(e, label))?;
                align_time += t.elapsed();
                let t = Instant::now();
                stacker
                    .push_prewarped(&out, k, &tables)
                    .map_err(|e| frame_error(e, label))?;
                compute += t.elapsed();
                // A kept frame becomes the warped one, for the fusion; its
                // buffer takes the next warp.
                std::mem::swap(f, &mut out);
                Ok(())
            },
        )?;
    }
    let t = Instant::now();
    let mut result = match kept {
        Some(mut result) => {
            stacker.finish_into(&mut result)?;
            result
        }
        None => stacker.finish()?,
    };
    compute += t.elapsed();

    // The depth regularised, then the AIF made again from the planes around
    // it (src/depth/mod.rs, src/fusion.rs).
    let t = Instant::now();
    if opts.depth_filter != DepthFilter::None {
        result.regularize_depth(&opts.depth_params)?;
    }
    let depth_time = t.elapsed();
    let mut fusion_time = Duration::ZERO;
    if opts.fusion == Fusion::Depth {
        let t = Instant::now();
        let decode_before = decode;
        let mut fusion = DepthGuidedFusion::new(&result, result.best_depth_um())?;
        let mut out = Frame::zeros(config.width, config.height, config.format)?;
        planes_again(
            &mut kept_frames,
            &mut decode,
            "fusing",
            &mut |i, label, f| {
                // Kept frames were corrected (and, on the CPU, warped) in
                // place by the warp pass.
                if let Some(l) = luts.as_ref().filter(|_| !keep) {
                    l[plane_of(i)].apply(f);
                }
                let f = match alignment.as_ref().filter(|_| warped && !warped_in_place) {
                    Some(a) => {
                        warp_plane(a, plane_of(i), f, &mut out)
                            .map_err(|e| frame_error(e, label))?;
                        &out
                    }
                    None => &*f,
                };
                fusion
                    .push(f, plane_of(i))
                    .map_err(|e| frame_error(e, label))
            },
        )?;
        result.aif = fusion.finish()?;
        fusion_time = t.elapsed().saturating_sub(decode - decode_before);
    }
    drop(kept_frames);
    let crop = match (&alignment, opts.crop) {
        (Some(a), true) if warped => {
            let rect = a.common_rect;
            if rect[2] == 0 || rect[3] == 0 {
                bail!("--crop: no rectangle is covered by every plane");
            }
            Some(rect)
        }
        _ => None,
    };
    let result = match crop {
        Some(rect) => align::crop_result(&result, rect)?,
        None => result,
    };

    // align.json when the frames were warped (or `--align on`): a stack
    // `auto` left as it was gets exactly the outputs it got before.
    let align_json = alignment
        .as_ref()
        .filter(|_| warped || mode == AlignMode::On || exposure);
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
            decode_s: decode.as_secs_f64(),
            compute_s: compute.as_secs_f64(),
            depth_s: depth_time.as_secs_f64(),
            fusion_s: fusion_time.as_secs_f64(),
            encode_s: 0.0,
            total_s: start.elapsed().as_secs_f64(),
        },
        inputs: source
            .inputs()
            .iter()
            .map(|p| p.display().to_string())
            .collect(),
        plane_files,
        skipped: skipped_files(&source),
        series: source
            .discoveries()
            .iter()
            .filter_map(|d| d.pattern())
            .collect(),
        // Set by `write_stack`: the files it writes, and the time it takes
        // (added to the total).
        outputs: Vec::new(),
    };
    let write = WriteOptions {
        serial: pipeline.serial_encode,
        sync: pipeline.sync,
    };
    let (summary, files) = match output::write_stack(out, &result, align_json, summary, write) {
        Ok(written) => written,
        // The one error on `out` itself: it could not be created.
        Err(Error::Io { path, source }) if path == out => {
            return Err(
                anyhow::Error::new(source).context(format!("cannot create {}", out.display()))
            )
        }
        Err(e) => return Err(e.into()),
    };
    Ok(Stacked {
        result,
        summary,
        files,
        engine: (stacker, source),
    })
}

/// The warp tables of frame `f` of plane `plane` into `out`'s geometry
/// (the reference's).
fn plane_tables(
    a: &align::Alignment,
    plane: usize,
    f: &Frame,
    out: &Frame,
) -> allfocus::Result<align::warp::Tables> {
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

/// Warps frame `f` of plane `plane` into the reference's geometry.
fn warp_plane(
    a: &align::Alignment,
    plane: usize,
    f: &Frame,
    out: &mut Frame,
) -> allfocus::Result<()> {
    let tables = plane_tables(a, plane, f, out)?;
    align::warp::warp_into(f, &tables, out)
}

/// The images of folder inputs that discovery left out.
pub fn skipped_files(source: &FrameSource) -> Vec<String> {
    source
        .discoveries()
        .iter()
        .flat_map(|d| d.skipped.iter().map(|p| p.display().to_string()))
        .collect()
}

/// The discovery's warnings (on stderr) and `N planes: first … last` (input
/// order, on stdout), so that a wrong count shows at once.
fn announce(source: &FrameSource, labels: &[String]) {
    for d in source.discoveries() {
        for w in [d.skipped_warning(), d.gap_warning()].into_iter().flatten() {
            eprintln!("warning: {w}");
        }
    }
    let short = |l: &String| {
        Path::new(l)
            .file_name()
            .map(|f| f.to_string_lossy().into_owned())
            .unwrap_or_else(|| l.clone())
    };
    match labels {
        [] => {}
        [only] => say!("1 plane: {}", short(only)),
        [first, .., last] => {
            let name = |l: &String| {
                if source.is_multipage() {
                    l.clone()
                } else {
                    short(l)
                }
            };
            say!("{} planes: {} … {}", labels.len(), name(first), name(last))
        }
    }
}
