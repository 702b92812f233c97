//! `allfocus eval`: scores a stack result folder (`allfocus stack --out`)
//! against the ground truth of a simulated stack (`allfocus simulate --out`),
//! with the halo at depth edges (`halo`, see `allfocus::eval::halo`) when the
//! truth has them (the occlusion scene).

use std::fs;
use std::path::{Path, PathBuf};

use allfocus::eval::{evaluate, halo_for_truth, psnr, ssim, EvalReport, HaloScores};
use allfocus::output::{
    AIF_PNG, AIF_TIF, ALIGN_JSON, CONFIDENCE_TIF, DEPTH_RAW_TIF, DEPTH_TIF, HEIGHT_PNG, INDEX_PNG,
    MASK_PNG, SUMMARY_JSON,
};
use allfocus::sim::Truth;
use allfocus::{io, Frame, PixelFormat, Pixels, StackResult};
use anyhow::{bail, Context, Result};

#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    /// The folder `allfocus simulate` wrote.
    #[arg(long, value_name = "DIR")]
    pub truth: PathBuf,
    /// The folder `allfocus stack` wrote.
    #[arg(long, value_name = "DIR", required_unless_present = "aif")]
    pub result: Option<PathBuf>,
    /// Scores only an AIF image made by another tool (PSNR and SSIM, and the
    /// halo where the truth has depth edges; a colour image of a grey stack
    /// is scored by its luma).
    #[arg(long, value_name = "IMAGE", conflicts_with = "result")]
    pub aif: Option<PathBuf>,
    /// Prints one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
}

/// Reads what `allfocus stack` wrote back into a [`StackResult`] (the peak
/// focus values are not written, so `peak` stays empty).
pub fn load_result(dir: &Path) -> Result<StackResult> {
    let summary_path = dir.join(SUMMARY_JSON);
    let text = fs::read_to_string(&summary_path)
        .with_context(|| format!("cannot read {}", summary_path.display()))?;
    let summary: serde_json::Value = serde_json::from_str(&text)
        .with_context(|| format!("{} is not valid JSON", summary_path.display()))?;
    let get = |key: &str| -> Result<u64> {
        summary[key]
            .as_u64()
            .with_context(|| format!("{} lacks {key:?}", summary_path.display()))
    };
    let (width, height, planes) = (
        get("width")? as u32,
        get("height")? as u32,
        get("planes")? as u32,
    );
    let swing_um = summary["parameters"]["swing_um"]
        .as_f64()
        .with_context(|| format!("{} lacks parameters.swing_um", summary_path.display()))?
        as f32;
    let aif_path = [dir.join(AIF_PNG), dir.join(AIF_TIF)]
        .into_iter()
        .find(|p| p.exists())
        .with_context(|| format!("no aif.png or aif.tif in {}", dir.display()))?;
    let aif = io::read_image(&aif_path)?;
    let index = match io::read_image(dir.join(INDEX_PNG))?.into_pixels() {
        Pixels::Gray16(v) => v,
        Pixels::Gray8(v) => v.into_iter().map(u16::from).collect(),
        Pixels::Rgb8(_) => bail!("index.png must be a grey image"),
    };
    let height_map = match io::read_image(dir.join(HEIGHT_PNG))?.into_pixels() {
        Pixels::Gray8(v) => v,
        _ => bail!("height.png must be an 8-bit grey image"),
    };
    let f32_map = |name: &str| -> Result<Vec<f32>> {
        let (w, h, v) = io::read_tiff_f32(dir.join(name))?;
        if (w, h) != (width, height) {
            bail!("{name} is {w}x{h}, summary.json says {width}x{height}");
        }
        Ok(v)
    };
    let result = StackResult {
        width,
        height,
        planes,
        swing_um,
        planes_pushed: planes,
        aif: Frame::new(aif.width(), aif.height(), aif.into_pixels())?,
        index,
        height_map,
        peak: Vec::new(),
        confidence: f32_map(CONFIDENCE_TIF)?,
        depth_um: Vec::new(),
        depth_regularized_um: Vec::new(),
        trusted: Vec::new(),
    };
    let mut result = result;
    // A regularised result: depth.tif is the regularised depth, the paper's
    // is depth_raw.tif and the validity mask mask.png.
    if dir.join(DEPTH_RAW_TIF).is_file() {
        result.depth_um = f32_map(DEPTH_RAW_TIF)?;
        result.depth_regularized_um = f32_map(DEPTH_TIF)?;
        if dir.join(MASK_PNG).is_file() {
            result.trusted = match io::read_image(dir.join(MASK_PNG))?.into_pixels() {
                Pixels::Gray8(v) if v.len() == result.depth_um.len() => {
                    v.into_iter().map(|m| m > 127).collect()
                }
                _ => bail!("{MASK_PNG} must be an 8-bit grey image of the result's size"),
            };
        }
    } else {
        result.depth_um = f32_map(DEPTH_TIF)?;
    }
    Ok(result)
}

/// `summary.json`'s `alignment.crop`, when the result was cropped.
fn crop_of(dir: &Path) -> Result<Option<[u32; 4]>> {
    let path = dir.join(SUMMARY_JSON);
    let v: serde_json::Value = serde_json::from_str(&fs::read_to_string(&path)?)
        .with_context(|| format!("{} is not valid JSON", path.display()))?;
    Ok(match &v["alignment"]["crop"] {
        serde_json::Value::Null => None,
        c => {
            Some(serde_json::from_value(c.clone()).with_context(|| {
                format!("{}: alignment.crop is not [x, y, w, h]", path.display())
            })?)
        }
    })
}

pub fn run(args: EvalArgs) -> Result<()> {
    let truth = Truth::load(&args.truth)?;
    if let Some(path) = &args.aif {
        let mut image = io::read_image(path)?;
        if matches!(image.pixels(), Pixels::Rgb8(_)) && truth.format() == PixelFormat::Gray8 {
            // Another tool's colour output of a grey stack: its luma.
            let v = image.view();
            let n = image.width() as usize * image.height() as usize;
            let luma = (0..n).map(|i| v.focus_value(i) as u8).collect();
            image = Frame::gray8(image.width(), image.height(), luma)?;
        }
        let max = truth.max_value() as f64;
        let (psnr_db, ssim) = (
            psnr(&image, &truth.aif, max)?,
            ssim(&image, &truth.aif, max)?,
        );
        let halo = halo_for_truth(&truth, &image)?;
        if args.json {
            let mut value = serde_json::json!({ "aif": { "psnr_db": psnr_db, "ssim": ssim } });
            if let (Some(h), Some(map)) = (&halo, value.as_object_mut()) {
                map.insert("halo".into(), serde_json::to_value(h)?);
            }
            say!("{value}");
        } else {
            say!(
                "  AIF   PSNR {psnr_db:.2} dB, SSIM {ssim:.4} ({})",
                path.display()
            );
            if let Some(h) = &halo {
                print_halo(h);
            }
        }
        return Ok(());
    }
    let dir = args
        .result
        .as_deref()
        .context("--result or --aif is needed")?;
    let result = load_result(dir)?;
    // A result written with `--crop` is scored on the same rectangle of the
    // truth.
    let crop = crop_of(dir)?;
    let truth = match crop {
        Some(rect) => truth.cropped(rect)?,
        None => truth,
    };
    let report = evaluate(&truth, &result)?;
    let alignment = score_alignment(&truth, dir)?;
    let halo = halo_for_truth(&truth, &result.aif)?;
    if args.json {
        let mut value = serde_json::to_value(report)?;
        if let Some(map) = value.as_object_mut() {
            if let Some(a) = &alignment {
                map.insert("alignment".into(), serde_json::to_value(a)?);
            }
            if let Some(h) = &halo {
                map.insert("halo".into(), serde_json::to_value(h)?);
            }
        }
        say!("{}", serde_json::to_string_pretty(&value)?);
    } else {
        print_report(&report);
        if let Some(a) = &alignment {
            say!(
                "  alignment: corner error RMS {:.3} px, max {:.3} px over {} planes",
                a.corner_rms_px,
                a.corner_max_px,
                a.per_plane_px.len()
            );
        }
        if let Some(h) = &halo {
            print_halo(h);
        }
    }
    Ok(())
}

/// The halo at the truth's depth edges, one line.
fn print_halo(h: &HaloScores) {
    say!(
        "  halo  width {} px, contrast loss {:.1} % (1-10 px), PSNR {:.2} dB at 1-10 px, {:.2} dB at 30-40 px",
        h.halo_width_px,
        100.0 * h.contrast_loss,
        h.near_psnr_db,
        h.far_psnr_db
    );
}

/// The alignment's corner error, when the truth knows the frames' motion
/// (`simulate --breathing/--drift/--rotation`) and the result has an
/// `align.json`.
fn score_alignment(truth: &Truth, dir: &Path) -> Result<Option<allfocus::align::AlignScore>> {
    let path = dir.join(ALIGN_JSON);
    if truth.transforms.is_empty() || !path.is_file() {
        return Ok(None);
    }
    let a: allfocus::align::Alignment = serde_json::from_slice(&fs::read(&path)?)
        .with_context(|| format!("{} is not an alignment", path.display()))?;
    let mut by_plane = vec![allfocus::align::Transform::IDENTITY; truth.planes];
    for (i, m) in truth.transforms.iter().enumerate() {
        let k = *truth
            .plane_index
            .get(i)
            .context("truth.json: more transforms than frames")?;
        by_plane[k] = allfocus::align::Transform { m: *m };
    }
    Ok(Some(allfocus::align::score(&a, &by_plane)?))
}

/// The report as a short table.
pub fn print_report(r: &EvalReport) {
    let d = &r.depth;
    say!(
        "{}x{}, {} planes of {:.3} µm (SWING {} µm)",
        r.width,
        r.height,
        r.planes,
        r.plane_um,
        r.swing_um
    );
    say!(
        "  AIF   PSNR {:.2} dB, SSIM {:.4}",
        r.aif.psnr_db,
        r.aif.ssim
    );
    say!(
        "  depth over {} mask pixels: RMSE {:.3} µm ({:.3} planes), MAE {:.3} µm, bias {:+.3} µm, {:.1} % within one plane",
        d.pixels,
        d.rmse_um,
        d.rmse_planes,
        d.mae_um,
        d.bias_um,
        100.0 * d.within_one_plane
    );
    say!(
        "  RMSE of the plane index alone {:.3} µm, of HEIGHT (Eq. 1) {:.3} µm",
        d.index_rmse_um,
        d.height_rmse_um
    );
    say!(
        "  RMSE over the most confident 80 % {:.3} µm, 50 % {:.3} µm",
        d.confident_80_rmse_um,
        d.confident_50_rmse_um
    );
    if let Some(raw) = &r.depth_raw {
        say!(
            "  the paper's per-pixel depth (depth_raw.tif): RMSE {:.3} µm, MAE {:.3} µm, {:.1} % within one plane",
            raw.rmse_um,
            raw.mae_um,
            100.0 * raw.within_one_plane
        );
    }
    if let (Some(t), Some(f)) = (&r.depth_trusted, r.trusted_fraction) {
        say!(
            "  over the validity mask ({:.1} % of the image, {} truth-mask pixels): RMSE {:.3} µm, {:.1} % within one plane",
            100.0 * f,
            t.pixels,
            t.rmse_um,
            100.0 * t.within_one_plane
        );
    }
}
