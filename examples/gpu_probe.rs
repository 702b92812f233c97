//! GPU throughput and a GPU == CPU spot check on synthetic frames:
//! `cargo run --release --example gpu_probe -- 512 30 gray8 [r a]`.
//!
//! Prints the adapter, the integer mismatches against the CPU path (should be
//! 0) and the median time of a full sweep (pushes + finish) in ns per pixel
//! per frame.
use std::sync::Arc;
use std::time::Instant;

use allfocus::gpu::{GpuContext, GpuOptions};
use allfocus::{Backend, FocusParams, Frame, PixelFormat, StackConfig, Stacker};

fn main() -> Result<(), allfocus::Error> {
    let args: Vec<String> = std::env::args().collect();
    let arg = |i: usize, d: u32| args.get(i).and_then(|s| s.parse().ok()).unwrap_or(d);
    let size = arg(1, 512);
    let planes = arg(2, 30) as usize;
    let format = match args.get(3).map(|s| s.as_str()) {
        Some("gray16") => PixelFormat::Gray16,
        Some("rgb8") => PixelFormat::Rgb8,
        _ => PixelFormat::Gray8,
    };
    let focus = FocusParams {
        dispersion_radius: arg(4, 1),
        area_radius: arg(5, 2),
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
    let config = StackConfig::new(size, size, format, planes).with_focus(focus);
    let ctx = Arc::new(GpuContext::new()?);
    println!(
        "adapter: {} ({:?}, {:?})",
        ctx.info.name, ctx.info.backend, ctx.info.device_type
    );
    let mut gpu = Stacker::with_gpu(config, ctx, GpuOptions::default())?;
    let mut cpu = Stacker::new(config, Backend::Cpu)?;
    for (k, f) in frames.iter().enumerate() {
        gpu.push(f, k)?;
        cpu.push(f, k)?;
    }
    let (g, c) = (gpu.finish()?, cpu.finish()?);
    let bad = (0..n)
        .filter(|&i| g.index[i] != c.index[i] || g.peak[i] != c.peak[i])
        .count();
    let depth = (0..n)
        .map(|i| (g.depth_um[i] - c.depth_um[i]).abs())
        .fold(0f32, f32::max);
    let conf = (0..n)
        .map(|i| (g.confidence[i] - c.confidence[i]).abs())
        .fold(0f32, f32::max);
    println!(
        "GPU vs CPU: {bad} integer mismatches, AIF equal: {}, max |Δdepth| {depth:e} µm, max |Δconf| {conf:e}",
        g.aif == c.aif
    );
    let cpu0 = cpu_seconds();
    let t0 = Instant::now();
    let mut times = Vec::new();
    let mut fin = Vec::new();
    for _ in 0..7 {
        let t = Instant::now();
        for (k, f) in frames.iter().enumerate() {
            gpu.push(f, k)?;
        }
        let t2 = Instant::now();
        gpu.finish()?;
        fin.push(t2.elapsed().as_secs_f64());
        times.push(t.elapsed().as_secs_f64());
    }
    let (wall, cpu_s) = (t0.elapsed().as_secs_f64(), cpu_seconds() - cpu0);
    fin.sort_by(f64::total_cmp);
    println!("finish median {:.2} ms", fin[3] * 1e3);
    times.sort_by(f64::total_cmp);
    let med = times[times.len() / 2];
    println!(
        "{size}x{size}x{planes} {format:?} r={} a={}: median sweep {:.2} ms, {:.0} frames/s, {:.2} ns/px",
        focus.dispersion_radius,
        focus.area_radius,
        med * 1e3,
        planes as f64 / med,
        med * 1e9 / (n as f64 * planes as f64)
    );
    // On a software adapter the "GPU" is these cores: CPU time shows how busy
    // they were, and how much other load on the machine inflated the wall time.
    if cpu_s > 0.0 {
        println!(
            "process CPU time {:.2} ns/px ({:.2} cores busy on average)",
            cpu_s * 1e9 / (7.0 * n as f64 * planes as f64),
            cpu_s / wall
        );
    }
    Ok(())
}

/// User + system CPU time of this process (Linux; 0 elsewhere).
fn cpu_seconds() -> f64 {
    let Ok(stat) = std::fs::read_to_string("/proc/self/stat") else {
        return 0.0;
    };
    // Fields after the command name: state, ppid, ..., utime (11th), stime.
    let rest = stat.rsplit(')').next().unwrap_or("");
    let f: Vec<&str> = rest.split_whitespace().collect();
    let tick = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok());
    match (tick(11), tick(12)) {
        (Some(u), Some(s)) => (u + s) / 100.0,
        _ => 0.0,
    }
}
