//! Steady-state CPU throughput on synthetic frames: `cargo run --release --example throughput -- 512 30 gray8`.
use allfocus::{Backend, Frame, PixelFormat, StackConfig, Stacker};
use std::time::Instant;

fn main() -> Result<(), allfocus::Error> {
    let args: Vec<String> = std::env::args().collect();
    let size: u32 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(512);
    let planes: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(30);
    let format = match args.get(3).map(|s| s.as_str()) {
        Some("gray16") => PixelFormat::Gray16,
        Some("rgb8") => PixelFormat::Rgb8,
        _ => PixelFormat::Gray8,
    };
    let n = (size * size) as usize;
    let mut rng = allfocus::sim::rng::Rng::new(1);
    let frames: Vec<Frame> = (0..planes)
        .map(|_| {
            let mut v = vec![0u8; n * format.channels()];
            for b in v.iter_mut() {
                *b = (rng.next_u64() >> 56) as u8;
            }
            match format {
                PixelFormat::Gray8 => Frame::gray8(size, size, v).unwrap(),
                PixelFormat::Rgb8 => Frame::rgb8(size, size, v).unwrap(),
                PixelFormat::Gray16 => {
                    Frame::gray16(size, size, v.iter().map(|&b| (b as u16) << 8).collect()).unwrap()
                }
            }
        })
        .collect();
    // The paper's 5×5 window, as `allfocus bench` and docs/performance.md use.
    let config =
        StackConfig::new(size, size, format, planes).with_focus(allfocus::FocusParams::PAPER);
    let mut s = Stacker::new(config, Backend::Cpu)?;
    let mut out = {
        for (k, f) in frames.iter().enumerate() {
            s.push(f, k)?;
        }
        s.finish()?
    };
    let mut times = Vec::new();
    let mut fin = Vec::new();
    for _ in 0..40 {
        let t = Instant::now();
        for (k, f) in frames.iter().enumerate() {
            s.push(f, k)?;
        }
        let t2 = Instant::now();
        s.finish_into(&mut out)?;
        fin.push(t2.elapsed().as_secs_f64());
        times.push(t.elapsed().as_secs_f64());
    }
    fin.sort_by(|a, b| a.partial_cmp(b).unwrap());
    println!("finish median {:.3} ms", fin[fin.len() / 2] * 1e3);
    times.sort_by(|a, b| a.partial_cmp(b).unwrap());
    println!("min sweep {:.3} ms", times[0] * 1e3);
    let med = times[times.len() / 2];
    let ns = med * 1e9 / (n as f64 * planes as f64);
    println!(
        "{size}x{size}x{planes} {format:?}: median sweep {:.3} ms, {:.0} frames/s, {:.3} ns/px",
        med * 1e3,
        planes as f64 / med,
        ns
    );
    Ok(())
}
