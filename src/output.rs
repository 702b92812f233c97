//! The files of a stack result and the schema of its `summary.json`, as
//! `allfocus stack` (and `batch`, `demo`) write them.
//!
//! A stack's output directory holds:
//!
//! | file | content |
//! |---|---|
//! | [`AIF_PNG`] (or [`AIF_TIF`] for 16-bit input) | the All-In-Focus image, in the input's format |
//! | [`HEIGHT_PNG`] | the HEIGHT map, 8-bit grey (paper B Eq. 3) |
//! | [`INDEX_PNG`] | the sharpest plane k of every pixel, 16-bit grey |
//! | [`DEPTH_TIF`] | the depth above plane 0, µm, 32-bit float: regularised (src/depth/mod.rs) unless `--depth-filter none`, else the paper's sub-plane depth |
//! | [`DEPTH_RAW_TIF`] | the paper's sub-plane depth, when `depth.tif` is the regularised one |
//! | [`MASK_PNG`] | 255 where the depth is trusted, 0 elsewhere (with the regularised depth) |
//! | [`DEPTH_COLOR_PNG`] | the depth in colour (Turbo), untrusted pixels grey (with the regularised depth) |
//! | [`CONFIDENCE_TIF`] | the confidence in [0, 1), 32-bit float |
//! | [`ALIGN_JSON`] | every plane's transform, when the frames were aligned |
//! | [`SUMMARY_JSON`] | [`Summary`]: sizes, backend, parameters, alignment, timings, inputs and the files written |
//!
//! [`write_stack`] writes them all, atomically as a set: every file is
//! staged under a temporary name (`NAME.tmp`, [`io::tmp_path`]) and the
//! staged files are renamed into place together at the end
//! ([`io::commit_staged`]), so a failed write leaves none of them behind (and
//! removes the directory when it created it). The image outputs are the list
//! of named jobs [`image_jobs`] makes; a new output is one more job there.

use std::fs;
use std::path::{Path, PathBuf};
use std::time::Instant;

use rayon::prelude::*;
use serde::Serialize;

use crate::align::{AlignMode, AlignModel, Alignment};
use crate::depth::{DepthFilter, DepthFilterParams};
use crate::error::{Error, Result};
use crate::focus::FocusMeasure;
use crate::frame::{Frame, FrameView, PixelFormat, PixelSlice, Pixels};
use crate::fusion::Fusion;
use crate::io::{self, Staged};
use crate::stack::StackResult;

/// The AIF of 8-bit grey and RGB input.
pub const AIF_PNG: &str = "aif.png";
/// The AIF of 16-bit input, kept at 16 bits.
pub const AIF_TIF: &str = "aif.tif";
/// The HEIGHT map, 8-bit grey.
pub const HEIGHT_PNG: &str = "height.png";
/// The sharpest plane of every pixel, 16-bit grey.
pub const INDEX_PNG: &str = "index.png";
/// The sub-plane depth in µm, a 32-bit float TIFF.
pub const DEPTH_TIF: &str = "depth.tif";
/// The paper's per-pixel depth when `depth.tif` holds the regularised one.
pub const DEPTH_RAW_TIF: &str = "depth_raw.tif";
/// Trusted pixels: 8-bit grey, 255 = trusted.
pub const MASK_PNG: &str = "mask.png";
/// The depth in colour, untrusted pixels grey.
pub const DEPTH_COLOR_PNG: &str = "depth_color.png";
/// The confidence in [0, 1), a 32-bit float TIFF.
pub const CONFIDENCE_TIF: &str = "confidence.tif";
/// The [`Summary`] of the stack.
pub const SUMMARY_JSON: &str = "summary.json";
/// Every plane's transform, when the frames' alignment was estimated.
pub const ALIGN_JSON: &str = "align.json";

/// `summary.json`'s `parameters`.
#[derive(Debug, Clone, Serialize)]
pub struct Parameters {
    pub measure: FocusMeasure,
    pub dispersion_radius: u32,
    pub area_radius: u32,
    pub swing_um: f32,
    pub plane_um: f32,
    pub descending: bool,
    /// `--depth-filter`: how `depth.tif` was regularised.
    pub depth_filter: DepthFilter,
    /// The regularisation's parameters; null with `--depth-filter none`.
    pub depth_filter_params: Option<DepthFilterParams>,
    /// `--fusion`: how the AIF was made.
    pub fusion: Fusion,
}

/// `summary.json`'s `alignment`.
#[derive(Debug, Clone, Serialize)]
pub struct AlignSummary {
    pub mode: AlignMode,
    pub model: AlignModel,
    /// `--align-reference` as given (null: the middle plane).
    pub reference_requested: Option<usize>,
    /// Whether `--align-exposure` matched every frame's brightness to the
    /// reference plane's (the gains and offsets are in align.json).
    pub exposure: bool,
    /// Whether `--crop` was given.
    pub crop_requested: bool,
    /// The reference plane k; null when nothing was estimated.
    pub reference: Option<usize>,
    /// Whether transforms were estimated (align.json written).
    pub estimated: bool,
    /// `auto`'s quick look: the largest corner shift between neighbours
    /// (px); below 0.2 px the stack counts as still and is not estimated
    /// further.
    pub quick_pair_shift_px: Option<f64>,
    /// Whether the frames were warped before stacking.
    pub warped: bool,
    pub max_corner_shift_px: Option<f64>,
    /// Planes that could not be aligned (they took a neighbour's transform).
    pub failed_planes: Vec<usize>,
    /// `--crop`'s rectangle `[x, y, width, height]` in reference pixels.
    pub crop: Option<[u32; 4]>,
}

/// `summary.json`'s `timings`, in seconds.
#[derive(Debug, Clone, Serialize)]
pub struct Timings {
    /// Estimating the alignment and warping the frames.
    pub align_s: f64,
    /// Choosing and initialising the backend (adapter probe, pipelines).
    pub setup_s: f64,
    /// Waiting for decoded frames (they are decoded ahead, on the pool).
    pub decode_s: f64,
    /// Pushing the frames and finishing the sweep.
    pub compute_s: f64,
    /// Regularising the depth.
    pub depth_s: f64,
    /// The fusion's second pass over the planes (decoding them again, when
    /// they were not kept, counts in `decode_s`).
    pub fusion_s: f64,
    /// Encoding and writing the outputs (not yet synced).
    pub encode_s: f64,
    /// From the start to the outputs written; their sync and rename follow.
    pub total_s: f64,
}

/// The content of `summary.json`.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    pub width: u32,
    pub height: u32,
    pub planes: usize,
    pub format: PixelFormat,
    /// `cpu` or `gpu`.
    pub backend: &'static str,
    /// The GPU adapter's name; null on the CPU.
    pub adapter: Option<String>,
    pub backend_reason: String,
    pub parameters: Parameters,
    pub alignment: AlignSummary,
    pub timings: Timings,
    /// The input files, in input order (one entry for a multi-page TIFF).
    pub inputs: Vec<String>,
    /// Every plane k (0 … N−1) and the file (or `FILE page P`) it came from.
    pub plane_files: Vec<PlaneFile>,
    /// Images of folder inputs left out: not in the folder's numbered series.
    pub skipped: Vec<String>,
    /// The numbered series of each folder input, `PREFIX#SUFFIX`.
    pub series: Vec<String>,
    /// The files written, relative to the output directory.
    pub outputs: Vec<String>,
}

/// One plane of `summary.json`'s `plane_files`.
#[derive(Debug, Clone, Serialize)]
pub struct PlaneFile {
    pub plane: usize,
    pub file: String,
}

/// How [`write_stack`] writes.
#[derive(Debug, Clone, Copy, Default)]
pub struct WriteOptions {
    /// Encodes the outputs one after the other on the calling thread rather
    /// than in parallel on the rayon pool, so that waiting for the disk
    /// blocks that thread and not a pool worker.
    pub serial: bool,
    /// Syncs the outputs to the disk before they are renamed into place
    /// ([`io::commit_staged`]).
    pub sync: bool,
}

/// The function that stages one output at the path it is given.
type StageFn<'a> = Box<dyn Fn(&Path) -> Result<Staged> + Sync + 'a>;

/// One output file of a stack: its name in the output directory and how it
/// is encoded.
pub struct OutputJob<'a> {
    /// The file name, e.g. [`AIF_PNG`].
    pub name: &'static str,
    stage: StageFn<'a>,
}

impl<'a> OutputJob<'a> {
    /// A job that stages the file `name` with `stage`, which is given the
    /// file's final path (it writes under the temporary name, as the
    /// `io::stage_*` functions do).
    pub fn new(name: &'static str, stage: impl Fn(&Path) -> Result<Staged> + Sync + 'a) -> Self {
        OutputJob {
            name,
            stage: Box::new(stage),
        }
    }

    /// Stages the file in the directory `out`.
    pub fn stage(&self, out: &Path) -> Result<Staged> {
        (self.stage)(&out.join(self.name))
    }
}

impl std::fmt::Debug for OutputJob<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OutputJob")
            .field("name", &self.name)
            .finish_non_exhaustive()
    }
}

/// The image outputs of a stack result, in the order `summary.json` lists
/// them: the AIF ([`AIF_PNG`], or [`AIF_TIF`] for 16-bit input),
/// [`HEIGHT_PNG`], [`INDEX_PNG`], [`DEPTH_TIF`] and [`CONFIDENCE_TIF`].
pub fn image_jobs(r: &StackResult) -> Result<Vec<OutputJob<'_>>> {
    let (w, h) = (r.width, r.height);
    let height_map = FrameView::new(w, h, PixelSlice::Gray8(&r.height_map))?;
    let index = FrameView::new(w, h, PixelSlice::Gray16(&r.index))?;
    let aif = if r.aif.format() == PixelFormat::Gray16 {
        OutputJob::new(AIF_TIF, |p| io::stage_tiff(p, &r.aif))
    } else {
        OutputJob::new(AIF_PNG, |p| io::stage_png(p, &r.aif))
    };
    let mut jobs = vec![
        aif,
        OutputJob::new(HEIGHT_PNG, move |p| io::stage_png(p, height_map)),
        OutputJob::new(INDEX_PNG, move |p| io::stage_png(p, index)),
        OutputJob::new(DEPTH_TIF, move |p| {
            io::stage_tiff_f32(p, w, h, r.best_depth_um())
        }),
        OutputJob::new(CONFIDENCE_TIF, move |p| {
            io::stage_tiff_f32(p, w, h, &r.confidence)
        }),
    ];
    if !r.depth_regularized_um.is_empty() {
        jobs.extend([
            OutputJob::new(DEPTH_RAW_TIF, move |p| {
                io::stage_tiff_f32(p, w, h, &r.depth_um)
            }),
            OutputJob::new(MASK_PNG, move |p| {
                let mask: Vec<u8> = r.trusted.iter().map(|&t| if t { 255 } else { 0 }).collect();
                io::stage_png(p, FrameView::new(w, h, PixelSlice::Gray8(&mask))?)
            }),
            OutputJob::new(DEPTH_COLOR_PNG, move |p| io::stage_png(p, &depth_color(r)?)),
        ]);
    }
    Ok(jobs)
}

/// The depth in colour: Turbo over 0 … SWING (plane 0 blue). With the
/// regularised depth, untrusted pixels are grey; without it, pixels are
/// dimmed by their confidence ([`io::colorize_depth`]).
pub fn depth_color(r: &StackResult) -> Result<Frame> {
    let range = (0.0, r.swing_um);
    if r.trusted.is_empty() {
        return io::colorize_depth(r.width, r.height, &r.depth_um, Some(&r.confidence), range);
    }
    let color = io::colorize_depth(r.width, r.height, r.best_depth_um(), None, range)?;
    let Pixels::Rgb8(mut rgb) = color.into_pixels() else {
        unreachable!("colorize_depth makes RGB")
    };
    for (px, _) in rgb.chunks_exact_mut(3).zip(&r.trusted).filter(|(_, &t)| !t) {
        px.copy_from_slice(&[128, 128, 128]);
    }
    Frame::rgb8(r.width, r.height, rgb)
}

/// Stages `jobs` in the directory `out`, in parallel on the rayon pool
/// unless `serial`; the staged files keep the jobs' order.
pub fn stage_jobs(out: &Path, jobs: &[OutputJob<'_>], serial: bool) -> Result<Vec<Staged>> {
    if serial {
        jobs.iter().map(|job| job.stage(out)).collect()
    } else {
        jobs.par_iter().map(|job| job.stage(out)).collect()
    }
}

/// Writes the image outputs of `r` ([`image_jobs`]) into `out` under
/// temporary names, in parallel unless `serial`.
pub fn stage_outputs(out: &Path, r: &StackResult, serial: bool) -> Result<Vec<Staged>> {
    stage_jobs(out, &image_jobs(r)?, serial)
}

/// Writes `value` as pretty-printed JSON with a final newline to `path`'s
/// temporary name.
pub fn stage_json(path: &Path, value: &impl Serialize) -> Result<Staged> {
    let mut bytes = serde_json::to_vec_pretty(value)
        .map_err(|e| Error::InvalidParameter(format!("summary: {e}")))?;
    bytes.push(b'\n');
    io::stage_bytes(path, &bytes)
}

/// Writes a stack result into the directory `out` (created if missing): the
/// image outputs, `align.json` when `alignment` is given, and `summary.json`,
/// all renamed into place together at the end (see the [module](self)).
///
/// `summary` is written with its `outputs` set to the files written (relative
/// to `out`, `summary.json` last) and its `timings.encode_s` to the time
/// taken here to stage them; `timings.total_s`, the time spent before this
/// call, has `encode_s` added. Returns that summary and the paths of the
/// files written. On failure nothing is left behind: the staged files are
/// removed, and so is `out` when this call created it. A failure to create
/// `out` is an [`Error::Io`] on `out` itself.
pub fn write_stack(
    out: &Path,
    result: &StackResult,
    alignment: Option<&Alignment>,
    mut summary: Summary,
    opts: WriteOptions,
) -> Result<(Summary, Vec<PathBuf>)> {
    let t = Instant::now();
    let created = !out.exists();
    fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    let written = (|| {
        let mut staged = stage_outputs(out, result, opts.serial)?;
        if let Some(a) = alignment {
            staged.push(stage_json(&out.join(ALIGN_JSON), a)?);
        }
        let encode_s = t.elapsed().as_secs_f64();
        summary.timings.encode_s = encode_s;
        summary.timings.total_s += encode_s;
        summary.outputs = staged
            .iter()
            .map(|s| file_name(s.path()))
            .chain([SUMMARY_JSON.to_string()])
            .collect();
        staged.push(stage_json(&out.join(SUMMARY_JSON), &summary)?);
        io::commit_staged(staged, opts.sync)
    })();
    match written {
        Ok(files) => Ok((summary, files)),
        Err(e) => {
            if created {
                let _ = fs::remove_dir(out);
            }
            Err(e)
        }
    }
}

fn file_name(p: &Path) -> String {
    p.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stack::{Backend, StackConfig, Stacker};
    use crate::Frame;

    fn result() -> StackResult {
        let config = StackConfig::new(8, 6, PixelFormat::Gray8, 2);
        let mut s = Stacker::new(config, Backend::Cpu).unwrap();
        for k in 0..2 {
            let px = (0..48).map(|i| ((i * 37 + k * 11) % 251) as u8).collect();
            s.push(&Frame::gray8(8, 6, px).unwrap(), k).unwrap();
        }
        s.finish().unwrap()
    }

    fn summary(r: &StackResult) -> Summary {
        Summary {
            width: r.width,
            height: r.height,
            planes: 2,
            format: r.aif.format(),
            backend: "cpu",
            adapter: None,
            backend_reason: String::new(),
            parameters: Parameters {
                measure: FocusMeasure::default(),
                dispersion_radius: 1,
                area_radius: 7,
                swing_um: 2.0,
                plane_um: 1.0,
                descending: false,
                depth_filter: DepthFilter::None,
                depth_filter_params: None,
                fusion: Fusion::Select,
            },
            alignment: AlignSummary {
                mode: AlignMode::None,
                model: AlignModel::default(),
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
                compute_s: 0.0,
                depth_s: 0.0,
                fusion_s: 0.0,
                encode_s: 0.0,
                total_s: 1.0,
            },
            inputs: Vec::new(),
            plane_files: Vec::new(),
            skipped: Vec::new(),
            series: Vec::new(),
            outputs: Vec::new(),
        }
    }

    #[test]
    fn write_stack_lists_what_it_wrote_and_creates_the_directory() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("new");
        let r = result();
        let (s, files) = write_stack(&out, &r, None, summary(&r), WriteOptions::default()).unwrap();
        let names = [
            AIF_PNG,
            HEIGHT_PNG,
            INDEX_PNG,
            DEPTH_TIF,
            CONFIDENCE_TIF,
            SUMMARY_JSON,
        ];
        assert_eq!(s.outputs, names);
        assert_eq!(files, names.map(|n| out.join(n)));
        assert!(s.timings.total_s >= 1.0 + s.timings.encode_s - 1e-9);
        let v: serde_json::Value =
            serde_json::from_slice(&fs::read(out.join(SUMMARY_JSON)).unwrap()).unwrap();
        assert_eq!(v["outputs"][5], SUMMARY_JSON);
        assert_eq!(fs::read_dir(&out).unwrap().count(), names.len());
    }

    #[test]
    fn a_failed_write_leaves_no_output_behind() {
        let dir = tempfile::tempdir().unwrap();
        // A directory where an output goes: its rename fails.
        fs::create_dir(dir.path().join(SUMMARY_JSON)).unwrap();
        fs::write(dir.path().join(SUMMARY_JSON).join("x"), b"x").unwrap();
        let r = result();
        let e = write_stack(dir.path(), &r, None, summary(&r), WriteOptions::default());
        assert!(e.is_err());
        let left: Vec<_> = fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(left, [SUMMARY_JSON]);
    }
}
