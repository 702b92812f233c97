//! `allfocus locate`: 3D positions of finger tips, needles, a pipette and
//! microspheres from one sweep, written as `locate.json` (the field names and
//! coordinates of the simulator's `truth.json`) and `overlay.png`.
//!
//! Inputs are those of `stack` (frames of one sweep, plane 0 first; a
//! simulator folder, whose `truth.json` only supplies the defaults of SWING,
//! pixel size and sweep direction), or a `stack` result folder (its
//! `aif.png`, `height.png` and `depth.tif`; LTPM and spheres only, since the
//! silhouette and template methods need the focal images). A result written
//! with `--crop` is read with its rectangle (summary.json's
//! `alignment.crop`): positions are reported in the reference frame's
//! coordinates, the overlay is the cropped AIF.

use std::path::{Path, PathBuf};
use std::time::Instant;

use allfocus::frame::Frame;
use allfocus::locate::Geometry;
use allfocus::{Backend, FocusParams, StackConfig, StackResult, Stacker};
use anyhow::{bail, Context, Result};

use allfocus::output::{AIF_PNG, AIF_TIF, DEPTH_RAW_TIF, DEPTH_TIF, HEIGHT_PNG, SUMMARY_JSON};

use super::stack::simulated_stack;

/// `locate.json`'s schema lives in the library, with the output file names.
pub use allfocus::locate::report::{self, LocateReport, LOCATE_JSON, OVERLAY_PNG};
/// `--layout`: how the glass enters the image, the library's
/// [`allfocus::locate::Layout`] itself.
pub use allfocus::locate::Layout as LayoutArg;
/// `--method`: the library's [`allfocus::locate::Method`] itself
/// (`clap::ValueEnum` behind the `cli` feature).
pub use allfocus::locate::Method as MethodArg;

#[derive(Debug, clap::Args)]
pub struct LocateArgs {
    /// Frames of one sweep (files, a directory, a multi-page TIFF, a
    /// simulator folder) or a `stack` result folder.
    #[arg(value_name = "INPUT", required = true)]
    pub inputs: Vec<PathBuf>,
    /// Locate the finger (or needle) tips [default when nothing is chosen:
    /// fingers and spheres].
    #[arg(long)]
    pub fingers: bool,
    /// Locate a micropipette's rounded tip.
    #[arg(long)]
    pub pipette: bool,
    /// Locate microspheres (Hough circles + Contour-Depth Averaging).
    #[arg(long)]
    pub spheres: bool,
    /// Tip method [default: ltpm for the vertical layout, silhouette for the horizontal].
    #[arg(long, value_enum)]
    pub method: Option<MethodArg>,
    /// SWING of the sweep, µm [default: the simulator's, else 1 µm per plane].
    #[arg(long, value_name = "UM")]
    pub swing: Option<f64>,
    /// Pixel size in the object plane, µm [default: the simulator's, else 1].
    #[arg(long, value_name = "P")]
    pub um_per_px: Option<f64>,
    /// How the glass enters the image [default: from --method, else the
    /// simulator's scene, else vertical].
    #[arg(long, value_enum)]
    pub layout: Option<LayoutArg>,
    /// The first input is the top plane (k = N−1), as in a down-sweep.
    #[arg(long)]
    pub descending: bool,
    /// Also print locate.json on stdout.
    #[arg(long)]
    pub json: bool,
    #[arg(long, short, value_name = "DIR")]
    pub out: PathBuf,
}

/// A sweep ready to locate in: its stack result and, unless it came from a
/// result folder, its frames in plane order.
struct Sweep {
    result: StackResult,
    /// A `stack --crop` result's rectangle of the reference frame.
    crop: Option<[u32; 4]>,
    frames: Option<Vec<Frame>>,
    geom: Geometry,
    scene: Option<allfocus::sim::Scene>,
    stack_ms: f64,
}

fn load_result_folder(dir: &Path, args: &LocateArgs) -> Result<Sweep> {
    let summary: serde_json::Value = serde_json::from_slice(
        &std::fs::read(dir.join(SUMMARY_JSON))
            .with_context(|| format!("cannot read {}", dir.join(SUMMARY_JSON).display()))?,
    )
    .with_context(|| format!("{} is not valid JSON", dir.join(SUMMARY_JSON).display()))?;
    let planes = summary["planes"]
        .as_u64()
        .context("summary.json has no `planes`")? as usize;
    let swing = args
        .swing
        .or_else(|| summary["parameters"]["swing_um"].as_f64())
        .context("summary.json has no SWING: pass --swing")?;
    let aif_path = [AIF_PNG, AIF_TIF]
        .iter()
        .map(|n| dir.join(n))
        .find(|p| p.is_file())
        .context("the result folder has no aif.png or aif.tif")?;
    let aif = allfocus::io::read_image(&aif_path)?;
    let height = allfocus::io::read_image(dir.join(HEIGHT_PNG))?;
    let allfocus::frame::Pixels::Gray8(height_map) = height.into_pixels() else {
        bail!(
            "{} is not an 8-bit grey image",
            dir.join(HEIGHT_PNG).display()
        );
    };
    // The paper's per-pixel depth, which LTPM and Contour-Depth Averaging
    // were measured with (docs/accuracy.md): depth_raw.tif when depth.tif
    // is the regularised one.
    let depth_file = [DEPTH_RAW_TIF, DEPTH_TIF]
        .iter()
        .map(|n| dir.join(n))
        .find(|p| p.is_file())
        .unwrap_or_else(|| dir.join(DEPTH_TIF));
    let (w, h, depth_um) = allfocus::io::read_tiff_f32(depth_file)?;
    if (w, h) != (aif.width(), aif.height()) || height_map.len() != depth_um.len() {
        bail!("aif, height and depth in {} differ in size", dir.display());
    }
    let n = depth_um.len();
    // A `--crop` result: positions go back into the reference frame.
    let crop = match &summary["alignment"]["crop"] {
        serde_json::Value::Null => None,
        rect => Some(
            serde_json::from_value::<[u32; 4]>(rect.clone())
                .ok()
                .filter(|r| (r[2], r[3]) == (w, h))
                .with_context(|| {
                    format!("summary.json's crop {rect} is not the {w}x{h} result's rectangle")
                })?,
        ),
    };
    Ok(Sweep {
        crop,
        result: StackResult {
            width: w,
            height: h,
            planes: planes as u32,
            swing_um: swing as f32,
            planes_pushed: planes as u32,
            aif,
            index: vec![0; n],
            height_map,
            peak: vec![0; n],
            depth_um,
            confidence: vec![0.0; n],
            depth_regularized_um: Vec::new(),
            trusted: Vec::new(),
        },
        frames: None,
        geom: Geometry {
            um_per_px: args.um_per_px.unwrap_or(1.0),
            swing_um: swing,
            planes,
        },
        scene: None,
        stack_ms: 0.0,
    })
}

fn load_sweep(args: &LocateArgs) -> Result<Sweep> {
    if let [dir] = args.inputs.as_slice() {
        if dir.is_dir() && dir.join(SUMMARY_JSON).is_file() && dir.join(HEIGHT_PNG).is_file() {
            return load_result_folder(dir, args);
        }
    }
    let (inputs, truth) = match simulated_stack(&args.inputs)? {
        Some((frames, truth)) => (frames, Some(truth)),
        None => (args.inputs.clone(), None),
    };
    let mut frames = allfocus::io::load_frames(&inputs)?;
    let descending = args.descending
        ^ truth
            .as_ref()
            .is_some_and(|t| t.direction == allfocus::sim::Direction::Down);
    if descending {
        frames.reverse();
    }
    let n = frames.len();
    let swing = args
        .swing
        .or(truth.as_ref().map(|t| t.swing_um))
        .unwrap_or(n as f64);
    let um_per_px = args
        .um_per_px
        .or(truth.as_ref().map(|t| t.um_per_px))
        .unwrap_or(1.0);
    let first = &frames[0];
    let cfg = StackConfig::new(first.width(), first.height(), first.format(), n)
        .with_swing(swing as f32)
        .with_focus(FocusParams::default());
    let start = Instant::now();
    let mut stacker = Stacker::new(cfg, Backend::Cpu)?;
    for (k, f) in frames.iter().enumerate() {
        stacker.push(f, k)?;
    }
    let result = stacker.finish()?;
    Ok(Sweep {
        result,
        crop: None,
        frames: Some(frames),
        geom: Geometry {
            um_per_px,
            swing_um: swing,
            planes: n,
        },
        scene: truth.map(|t| t.scene),
        stack_ms: start.elapsed().as_secs_f64() * 1e3,
    })
}

pub fn run(args: LocateArgs) -> Result<()> {
    if let Some(p) = args.um_per_px {
        if !(p.is_finite() && p > 0.0) {
            bail!("--um-per-px {p} must be a positive number");
        }
    }
    if let Some(s) = args.swing {
        if !(s.is_finite() && s > 0.0) {
            bail!("--swing {s} must be a positive number");
        }
    }
    let sweep = load_sweep(&args)?;
    let (method, layout) = report::choose(
        args.method,
        args.layout,
        sweep.scene == Some(allfocus::sim::Scene::Needles),
    );
    let (mut report, frame) = LocateReport::search(
        method,
        layout,
        &sweep.result,
        sweep.frames.as_deref(),
        &sweep.geom,
        report::Wanted {
            fingers: args.fingers,
            pipette: args.pipette,
            spheres: args.spheres,
        },
        sweep.stack_ms,
    )?;
    // The overlay shows the result's pixels; the report the reference's.
    if let Some(rect) = sweep.crop {
        report.uncrop(rect);
    }
    if args.um_per_px.is_none() && sweep.scene.is_none() {
        eprintln!("warning: no --um-per-px given: positions in µm assume 1 µm per pixel");
    }
    match report.write(&args.out, &frame) {
        Ok(_) => {}
        // The one error on `out` itself: it could not be created.
        Err(allfocus::Error::Io { path, source }) if path == args.out => {
            return Err(
                anyhow::Error::new(source).context(format!("cannot create {}", args.out.display()))
            )
        }
        Err(e) => return Err(e.into()),
    }
    for f in report.fingers.iter().chain(&report.pipette) {
        let t = &f.tip;
        say!(
            "{:>8}: tip ({:.1}, {:.1}, {:.1}) µm{}{}",
            t.name,
            t.tip_um[0],
            t.tip_um[1],
            t.tip_um[2],
            t.inclination_deg
                .map(|a| format!(", inclination {a:.1}°"))
                .unwrap_or_default(),
            f.pattern
                .as_ref()
                .map(|p| format!(", lines {p}"))
                .unwrap_or_default()
        );
    }
    for s in &report.spheres {
        say!(
            "  sphere: centre ({:.1}, {:.1}, {:.1}) µm, diameter {:.1} µm",
            s.center_um[0],
            s.center_um[1],
            s.center_um[2],
            2.0 * s.radius_um
        );
    }
    for (what, why) in &report.not_found {
        say!("{what:>8}: {why}");
    }
    if args.json {
        let json = report.to_json_pretty()?;
        say!("{}", String::from_utf8_lossy(&json));
    }
    say!(
        "wrote {}, {}",
        args.out.join(LOCATE_JSON).display(),
        args.out.join(OVERLAY_PNG).display()
    );
    Ok(())
}
