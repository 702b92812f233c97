//! `allfocus align`: estimates every frame's transform to the reference
//! plane and writes the aligned frames and `align.json`, as `stack` would
//! align them before stacking (src/align/mod.rs); with `--calibrate`, the
//! per-plane table that `live --align-table` applies while streaming
//! (src/align/table.rs).

use std::fs;
use std::path::PathBuf;

use allfocus::align::table::{self, AlignTable};
use allfocus::align::{self, AlignModel, AlignOptions, Alignment};
use allfocus::io::{self, DiscoverOptions, FrameSource};
use allfocus::PixelFormat;
use anyhow::{bail, Context, Result};
use rayon::prelude::*;

#[derive(Debug, clap::Args)]
pub struct AlignArgs {
    /// Frames: image files, one directory (its numbered series) or one
    /// multi-page TIFF, in plane order.
    #[arg(value_name = "INPUT", required = true)]
    pub inputs: Vec<PathBuf>,
    /// Output directory: aligned_NNN.png (.tif for 16-bit) and align.json;
    /// with --calibrate, the table file.
    #[arg(long, short, value_name = "DIR|FILE")]
    pub out: PathBuf,
    /// Write only the per-plane transform table (--out FILE, JSON, with N
    /// and the frame size) for `live --align-table` and the acquisition API:
    /// one sweep of any textured target calibrates an objective's breathing.
    #[arg(long)]
    pub calibrate: bool,
    /// translation, similarity or affine.
    #[arg(long, value_name = "MODEL", default_value = "similarity")]
    pub align_model: AlignModel,
    /// The plane k the others are aligned to [default: the middle, N/2].
    #[arg(long, value_name = "K")]
    pub align_reference: Option<usize>,
    /// The first input is the top plane (k = N−1).
    #[arg(long)]
    pub descending: bool,
}

pub fn run(args: AlignArgs) -> Result<()> {
    let discovery = DiscoverOptions::default();
    let source = FrameSource::open_with(&args.inputs, &discovery)?;
    let n = source.len();
    if n < 2 {
        bail!("alignment needs at least 2 frames, got {n}");
    }
    if args.calibrate {
        if args.out.is_dir() {
            bail!(
                "--out {}: with --calibrate, --out is the table file, not a directory",
                args.out.display()
            );
        }
    } else if args.out.exists() && !args.out.is_dir() {
        bail!(
            "--out {}: exists and is not a directory",
            args.out.display()
        );
    }
    let plane_of = |i: usize| if args.descending { n - 1 - i } else { i };
    let frames: Vec<allfocus::Frame> = source.collect::<allfocus::Result<_>>()?;
    let (w, h) = (frames[0].width(), frames[0].height());
    let options = AlignOptions {
        mode: align::AlignMode::On,
        model: args.align_model,
        reference: args.align_reference,
        exposure: false,
    };
    let a = table::estimate_frames(&frames, &plane_of, &options)?;
    warn_failures(&a);
    if args.calibrate {
        let t = AlignTable::from_alignment(&a)?;
        io::commit_staged(vec![t.stage(&args.out)?], true)?;
        let shifts: Vec<String> = (0..n)
            .map(|k| format!("{:.2}", t.max_corner_shift(k)))
            .collect();
        say!(
            "max corner shift per plane k = 0..{} (px): {}",
            n - 1,
            shifts.join(" ")
        );
        say!(
            "calibrated {n} planes of {w}x{h} to plane {} ({:?}): corners move by up to {:.2} px; wrote {}",
            a.reference,
            a.model,
            a.max_corner_shift_px,
            args.out.display()
        );
        return Ok(());
    }
    fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let digits = n.saturating_sub(1).to_string().len().max(3);
    let mut staged = frames
        .par_iter()
        .enumerate()
        .map(|(i, f)| {
            let k = plane_of(i);
            let warped = align::warp::warp(f, &a.transform(k), w, h)?;
            if f.format() == PixelFormat::Gray16 {
                io::stage_tiff(args.out.join(format!("aligned_{k:0digits$}.tif")), &warped)
            } else {
                io::stage_png(args.out.join(format!("aligned_{k:0digits$}.png")), &warped)
            }
        })
        .collect::<allfocus::Result<Vec<_>>>()?;
    staged.push(allfocus::output::stage_json(
        &args.out.join(allfocus::output::ALIGN_JSON),
        &a,
    )?);
    let files = io::commit_staged(staged, false)?;
    say!(
        "aligned {n} planes of {w}x{h} to plane {} ({:?}): corners move by up to {:.2} px",
        a.reference,
        a.model,
        a.max_corner_shift_px
    );
    say!(
        "wrote {} aligned frames and align.json to {}",
        files.len() - 1,
        args.out.display()
    );
    Ok(())
}

fn warn_failures(a: &Alignment) {
    for p in a.planes.iter().filter(|p| p.failure.is_some()) {
        eprintln!(
            "warning: plane {} could not be aligned ({})",
            p.plane,
            p.failure.as_deref().unwrap_or_default()
        );
    }
}
