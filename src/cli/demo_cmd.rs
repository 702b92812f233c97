//! `allfocus demo`: renders a synthetic focal sweep ([`super::demo::Scene`]),
//! writes its frames as PNG files, stacks them from disk exactly as
//! `allfocus stack` does, and adds a colour picture of the depth map.

use std::fs;
use std::path::PathBuf;
use std::time::Instant;

use allfocus::{io, FocusParams, PixelFormat};
use anyhow::{Context, Result};
use rayon::prelude::*;

use super::demo::Scene;
use super::stack::{format_name, stack_to_dir, StackOptions};
use super::BackendArg;

const WIDTH: u32 = 512;
const HEIGHT: u32 = 384;
const PLANES: usize = 60;
const SWING_UM: f32 = 80.0;
const SEED: u64 = 2024;

#[derive(Debug, clap::Args)]
pub struct DemoArgs {
    /// Where to write the frames and results.
    #[arg(long, short, value_name = "DIR", default_value = "allfocus-demo")]
    pub out: PathBuf,
    #[arg(long, value_enum, default_value_t = BackendArg::Auto)]
    pub backend: BackendArg,
}

pub fn run(args: DemoArgs) -> Result<()> {
    let out = &args.out;
    let frames_dir = out.join("frames");
    fs::create_dir_all(&frames_dir)
        .with_context(|| format!("cannot create {}", frames_dir.display()))?;

    let t = Instant::now();
    let scene = Scene::new(WIDTH, HEIGHT, PLANES, SWING_UM, SEED);
    let files: Vec<PathBuf> = (0..PLANES)
        .map(|k| frames_dir.join(format!("plane_{k:03}.png")))
        .collect();
    files
        .par_iter()
        .enumerate()
        .try_for_each(|(k, path)| io::write_png(path, &scene.render(k, PixelFormat::Rgb8)?))?;
    let render_s = t.elapsed().as_secs_f64();

    let opts = StackOptions {
        backend: args.backend.into(),
        focus: FocusParams::default(),
        swing_um: Some(SWING_UM),
        descending: false,
    };
    let done = stack_to_dir(&files, out, &opts)?;
    let r = &done.result;
    let color = io::colorize_depth(
        r.width,
        r.height,
        &r.depth_um,
        Some(&r.confidence),
        (0.0, SWING_UM),
    )?;
    let color_path = out.join("depth_color.png");
    io::write_png(&color_path, &color)?;

    let s = &done.summary;
    let plane_um = SWING_UM / PLANES as f32;
    let mut err: Vec<f32> = r
        .depth_um
        .iter()
        .zip(scene.truth_um())
        .map(|(d, t)| (d - t).abs())
        .collect();
    err.sort_by(f32::total_cmp);
    let median = err[err.len() / 2];
    let p90 = err[err.len() * 9 / 10];

    say!(
        "allfocus demo: {PLANES} planes of {WIDTH}x{HEIGHT} {}, SWING {SWING_UM} µm ({plane_um:.3} µm per plane)",
        format_name(s.format)
    );
    say!(
        "  rendered and wrote the frames in {render_s:.2} s: {}",
        frames_dir.join("plane_000.png … plane_059.png").display()
    );
    say!(
        "  stacked on {}{} ({}) in {:.2} s: setup {:.2} s, decode {:.2} s, compute {:.3} s ({:.0} frames/s), encode {:.2} s",
        s.backend,
        s.adapter
            .as_deref()
            .map(|a| format!(" [{a}]"))
            .unwrap_or_default(),
        s.backend_reason,
        s.timings.total_s,
        s.timings.setup_s,
        s.timings.decode_s,
        s.timings.compute_s,
        PLANES as f64 / s.timings.compute_s.max(1e-9),
        s.timings.encode_s
    );
    say!(
        "  depth vs ground truth: median |error| {median:.2} µm ({:.2} planes), 90th percentile {p90:.2} µm",
        median / plane_um
    );
    say!(
        "  results in {}: {}, depth_color.png",
        out.display(),
        s.outputs.join(", ")
    );
    Ok(())
}
