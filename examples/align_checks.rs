//! The registration figures of docs/accuracy.md that no CLI command gives:
//!
//! `cargo run --release --example align_checks -- SIM [RESULT]`
//!
//! - the warp's cost on texture: a frame of the simulated stack SIM shifted
//!   by (0.37, 0.61) px and back, PSNR against itself;
//! - SIM (made with `simulate --breathing/--drift/--rotation`) stacked with
//!   its true transforms (`--fusion select`'s path, in the library), and,
//!   given RESULT (a `stack` folder), with RESULT's align.json, AIF PSNR
//!   overall and 32 px inside the border.
use allfocus::align::{warp, Transform};
use allfocus::sim::{frame_file_name, Truth};
use allfocus::{io, Backend, Frame, Pixels, StackConfig, Stacker};

fn interior_psnr(a: &Frame, b: &Frame, margin: usize) -> f64 {
    let (w, h) = (a.width() as usize, a.height() as usize);
    let (Pixels::Gray8(p), Pixels::Gray8(q)) = (a.pixels(), b.pixels()) else {
        panic!("8-bit grey frames expected")
    };
    let (mut se, mut n) = (0.0, 0.0);
    for y in margin..h - margin {
        for x in margin..w - margin {
            let d = p[y * w + x] as f64 - q[y * w + x] as f64;
            se += d * d;
            n += 1.0;
        }
    }
    10.0 * (255.0f64 * 255.0 / (se / n)).log10()
}

fn matrix(v: &serde_json::Value) -> [[f64; 3]; 2] {
    let at = |r: usize, c: usize| v[r][c].as_f64().expect("a 2x3 matrix");
    [
        [at(0, 0), at(0, 1), at(0, 2)],
        [at(1, 0), at(1, 1), at(1, 2)],
    ]
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let dir = std::path::Path::new(args.get(1).ok_or("usage: align_checks SIM [RESULT]")?);
    let truth = Truth::load(dir)?;
    let n = truth.planes;
    let frames: Vec<Frame> = (0..n)
        .map(|k| io::read_image(dir.join(frame_file_name(k, n))))
        .collect::<Result<_, _>>()?;
    let (w, h) = (frames[0].width(), frames[0].height());

    let f = &frames[n / 2];
    let t = Transform::translation(0.37, 0.61);
    let back = warp::warp(&warp::warp(f, &t, w, h)?, &t.inverse(), w, h)?;
    println!("shift and back: {:.2} dB", interior_psnr(&back, f, 8));

    let mut runs: Vec<(&str, Vec<[[f64; 3]; 2]>)> = Vec::new();
    if !truth.transforms.is_empty() {
        runs.push(("true transforms", truth.transforms.clone()));
    }
    if let Some(result) = args.get(2) {
        let a: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(
            std::path::Path::new(result).join("align.json"),
        )?)?;
        let planes = a["planes"].as_array().ok_or("align.json has no planes")?;
        // align.json lists planes k; frames are in file order.
        let by_plane: Vec<_> = planes.iter().map(|p| matrix(&p["matrix"])).collect();
        runs.push((
            "estimated",
            truth.plane_index.iter().map(|&k| by_plane[k]).collect(),
        ));
    }
    for (name, transforms) in runs {
        let config =
            StackConfig::new(w, h, frames[0].format(), n).with_swing(truth.swing_um as f32);
        let mut stacker = Stacker::new(config, Backend::Cpu)?;
        for (i, frame) in frames.iter().enumerate() {
            let warped = warp::warp(frame, &Transform { m: transforms[i] }, w, h)?;
            stacker.push(&warped, truth.plane_index[i])?;
        }
        let r = stacker.finish()?;
        println!(
            "stacked with the {name}: AIF {:.2} dB, {:.2} dB 32 px inside",
            allfocus::eval::psnr(&r.aif, &truth.aif, truth.max_value() as f64)?,
            interior_psnr(&r.aif, &truth.aif, 32)
        );
    }
    Ok(())
}
