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
use allfocus::locate::ltpm::{self, LtpmParams};
use allfocus::locate::silhouette::{self, SilhouetteParams};
use allfocus::locate::spheres::{self, SphereParams};
use allfocus::locate::template::{self, TemplateParams, TipTemplate};
use allfocus::locate::{overlay, Geometry, Tip};
use allfocus::{Backend, FocusParams, StackConfig, StackResult, Stacker};
use anyhow::{bail, Context, Result};

use allfocus::output::{AIF_PNG, AIF_TIF, DEPTH_RAW_TIF, DEPTH_TIF, HEIGHT_PNG, SUMMARY_JSON};

use super::stack::simulated_stack;

/// `locate.json`'s schema lives in the library, with the output file names.
pub use allfocus::locate::report::{
    FingerEntry, LocateReport, LocateTimings, LOCATE_JSON, OVERLAY_PNG,
};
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
    let (mut want_fingers, want_pipette, mut want_spheres) =
        (args.fingers, args.pipette, args.spheres);
    if !want_fingers && !want_pipette && !want_spheres {
        want_fingers = true;
        want_spheres = true;
    }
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
    let layout = args.layout.unwrap_or(match (args.method, sweep.scene) {
        (Some(MethodArg::Silhouette | MethodArg::Template), _) => LayoutArg::Horizontal,
        (Some(MethodArg::Ltpm), _) => LayoutArg::Vertical,
        (None, Some(allfocus::sim::Scene::Needles)) => LayoutArg::Horizontal,
        _ => LayoutArg::Vertical,
    });
    let method = args.method.unwrap_or(match layout {
        LayoutArg::Horizontal => MethodArg::Silhouette,
        LayoutArg::Vertical => MethodArg::Ltpm,
    });
    let geom = sweep.geom;
    let result = &sweep.result;
    let mut report = LocateReport {
        method,
        layout,
        width: result.width,
        height: result.height,
        um_per_px: geom.um_per_px,
        swing_um: geom.swing_um,
        planes: geom.planes,
        fingers: Vec::new(),
        pipette: None,
        spheres: Vec::new(),
        not_found: Default::default(),
        timings_ms: LocateTimings {
            stack: sweep.stack_ms,
            ..LocateTimings::default()
        },
        crop: None,
    };
    let mut lines = Vec::new();
    let start = Instant::now();
    if want_fingers {
        let found = match method {
            MethodArg::Ltpm => ltpm::analyse(result, &geom, &LtpmParams::default()).map(|r| {
                lines.extend(r.lines.iter().copied());
                FingerEntry::from_ltpm(r)
            }),
            MethodArg::Silhouette | MethodArg::Template => {
                let frames = sweep.frames.as_deref().context(
                    "the silhouette and template methods need the focal images, not a stack result folder",
                )?;
                let params = SilhouetteParams {
                    layout,
                    ..SilhouetteParams::default()
                };
                let tips = silhouette::locate_needles(&result.aif, frames, &geom, &params);
                if method == MethodArg::Template {
                    // The template is taken once from the silhouette tip
                    // (paper A §V.A step 1), then found again in the sweep.
                    tips.and_then(|tips| {
                        let tp = TemplateParams {
                            layout: params.layout,
                            ..TemplateParams::default()
                        };
                        tips.into_iter()
                            .map(|t| {
                                let tpl =
                                    TipTemplate::capture(&t.name, &result.aif, t.tip_px, &tp)?;
                                template::locate_with_template(
                                    &tpl,
                                    &result.aif,
                                    frames,
                                    &geom,
                                    &tp,
                                )
                            })
                            .collect::<allfocus::Result<Vec<Tip>>>()
                    })
                } else {
                    tips
                }
                .map(|t| t.into_iter().map(FingerEntry::plain).collect())
            }
        };
        match found {
            Ok(f) => report.fingers = f,
            Err(e) => {
                report.not_found.insert("fingers".into(), e.to_string());
            }
        }
    }
    if want_pipette {
        let params = LtpmParams {
            pipette: true,
            ..LtpmParams::default()
        };
        match ltpm::analyse(result, &geom, &params) {
            Ok(r) => {
                lines.extend(r.lines.iter().copied());
                report.pipette = FingerEntry::from_ltpm(r).into_iter().next();
            }
            Err(e) => {
                report.not_found.insert("pipette".into(), e.to_string());
            }
        }
    }
    report.timings_ms.fingers = start.elapsed().as_secs_f64() * 1e3;
    if want_spheres {
        let start = Instant::now();
        match spheres::locate_spheres(result, &geom, &SphereParams::default()) {
            Ok(s) => report.spheres = s,
            Err(e) => {
                report.not_found.insert("spheres".into(), e.to_string());
            }
        }
        report.timings_ms.spheres = start.elapsed().as_secs_f64() * 1e3;
    }

    // The overlay: lines by type, tips, circles.
    let mut img = overlay::base(&result.aif);
    overlay::draw_lines(&mut img, &lines);
    let tips: Vec<Tip> = report
        .fingers
        .iter()
        .chain(&report.pipette)
        .map(|f| f.tip.clone())
        .collect();
    overlay::draw_tips(&mut img, &tips);
    overlay::draw_spheres(&mut img, &report.spheres);

    // The overlay shows the result's pixels; the report the reference's.
    if let Some(rect) = sweep.crop {
        report.uncrop(rect);
    }
    if args.um_per_px.is_none() && sweep.scene.is_none() {
        eprintln!("warning: no --um-per-px given: positions in µm assume 1 µm per pixel");
    }
    let (w, h) = img.dimensions();
    let frame = Frame::rgb8(w, h, img.into_raw())?;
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
