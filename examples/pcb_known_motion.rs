//! Registration on real texture with a known answer (docs/accuracy.md,
//! "The pcb frames warped by known transforms"):
//!
//! `cargo run --release --example pcb_known_motion -- FRAME...`
//!
//! The frames (e.g. `../shared/data/pcb/pcb_*.jpg`, a real stack that
//! breathes) are aligned as they are, giving `A_k`; then each is moved by a
//! known transform `K_k` (`sim::plane_motion`: 0.5 % breathing, 3 px drift
//! and 0.05° a plane, the middle plane still) and aligned again. Where the
//! estimator is consistent, the second estimate is `K_k⁻¹ ∘ A_k` (frame'
//! (x) = frame(K_k·x), so frame'(K_k⁻¹·A_k·p) = ref(p)). Prints each plane's
//! largest corner distance between the two (px, full size), then the RMS
//! and the largest.
use allfocus::align::{table::estimate_frames, warp, AlignOptions};
use allfocus::{io, sim, Frame};
use rayon::prelude::*;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let paths: Vec<String> = std::env::args().skip(1).collect();
    if paths.len() < 2 {
        return Err("usage: pcb_known_motion FRAME FRAME...".into());
    }
    let frames: Vec<Frame> = paths.iter().map(io::read_image).collect::<Result<_, _>>()?;
    let (w, h) = (frames[0].width(), frames[0].height());
    let n = frames.len();
    let plane_of = |i: usize| i;
    let options = AlignOptions::default();
    let before = estimate_frames(&frames, &plane_of, &options)?;
    let known = sim::plane_motion(n, w, h, 0.5, 3.0, 0.05);
    let moved: Vec<Frame> = frames
        .par_iter()
        .zip(&known)
        .map(|(f, k)| warp::warp(f, k, w, h))
        .collect::<Result<_, _>>()?;
    let after = estimate_frames(&moved, &plane_of, &options)?;
    let mut errors = Vec::new();
    for (k, known_k) in known.iter().enumerate() {
        let want = known_k.inverse().compose(&before.transform(k));
        let e = after
            .transform(k)
            .max_corner_distance(&want, w as f64, h as f64);
        println!(
            "plane {k}: known motion moves a corner {:.2} px, recovered within {e:.3} px",
            known_k.max_corner_shift(w as f64, h as f64)
        );
        errors.push(e);
    }
    let rms = (errors.iter().map(|e| e * e).sum::<f64>() / n as f64).sqrt();
    let max = errors.iter().copied().fold(0.0, f64::max);
    println!("{n} planes of {w}x{h}: corner error RMS {rms:.3} px, max {max:.3} px");
    Ok(())
}
