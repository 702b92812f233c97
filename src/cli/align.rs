//! `allfocus align`: estimates every frame's transform to the reference
//! plane and writes the aligned frames and `align.json`, as `stack` would
//! align them before stacking (src/align/mod.rs).

use std::fs;
use std::path::PathBuf;

use allfocus::align::{self, AlignModel, AlignOptions};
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
    /// Output directory: aligned_NNN.png (.tif for 16-bit) and align.json.
    #[arg(long, short, value_name = "DIR")]
    pub out: PathBuf,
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
    if args.out.exists() && !args.out.is_dir() {
        bail!(
            "--out {}: exists and is not a directory",
            args.out.display()
        );
    }
    let plane_of = |i: usize| if args.descending { n - 1 - i } else { i };
    let frames: Vec<allfocus::Frame> = source.collect::<allfocus::Result<_>>()?;
    let (w, h) = (frames[0].width(), frames[0].height());
    if let Some(f) = frames.iter().find(|f| (f.width(), f.height()) != (w, h)) {
        bail!(
            "frames differ in size: {}x{} and {}x{}",
            w,
            h,
            f.width(),
            f.height()
        );
    }
    let reduction = align::reduction_for(w, h);
    let reduced: Vec<_> = frames
        .par_iter()
        .map(|f| align::reduce(f, reduction))
        .collect();
    let options = AlignOptions {
        mode: align::AlignMode::On,
        model: args.align_model,
        reference: args.align_reference,
        exposure: false,
    };
    let a = align::estimate(&reduced, &plane_of, w, h, reduction, &options)?;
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
    for p in a.planes.iter().filter(|p| p.failure.is_some()) {
        eprintln!(
            "warning: plane {} could not be aligned ({})",
            p.plane,
            p.failure.as_deref().unwrap_or_default()
        );
    }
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
