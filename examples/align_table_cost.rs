//! The cost per frame of a calibrated alignment table in the stream:
//! `cargo run --release --example align_table_cost -- 512 60 cpu 5` (or
//! `gpu`) times `Stacker::push` against `Stacker::push_warped` with the table
//! of a 0.5 %-a-plane breathing (`sim::plane_motion`), the median of 5 (the
//! last argument) rounds of 4 sweeps each, alternating (docs/performance.md, "Calibrated breathing in
//! real time").
use std::time::Instant;

use allfocus::align::table::AlignTable;
use allfocus::align::AlignModel;
use allfocus::{Backend, Frame, StackConfig, Stacker};

fn main() -> Result<(), allfocus::Error> {
    let args: Vec<String> = std::env::args().collect();
    let size: u32 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(512);
    let planes: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(60);
    let backend = match args.get(3).map(String::as_str) {
        Some("gpu") => Backend::Gpu,
        _ => Backend::Cpu,
    };
    let rounds: usize = args.get(4).and_then(|s| s.parse().ok()).unwrap_or(5).max(1);
    let mut rng = allfocus::sim::rng::Rng::new(1);
    let frames: Vec<Frame> = (0..planes)
        .map(|_| {
            let v = (0..size * size)
                .map(|_| (rng.next_u64() >> 56) as u8)
                .collect();
            Frame::gray8(size, size, v).unwrap()
        })
        .collect();
    let motion = allfocus::sim::plane_motion(planes, size, size, 0.5, 0.0, 0.0);
    let table = AlignTable::new(AlignModel::Similarity, planes / 2, size, size, motion)?;
    let config = StackConfig::new(size, size, frames[0].format(), planes);
    let mut s = Stacker::new(config, backend)?;
    let mut sweep = |warped: bool| -> Result<f64, allfocus::Error> {
        let t = Instant::now();
        for (k, f) in frames.iter().enumerate() {
            if warped {
                s.push_warped(f, k, table.tables(k))?;
            } else {
                s.push(f, k)?;
            }
        }
        s.finish()?;
        Ok(t.elapsed().as_secs_f64() * 1e3 / planes as f64)
    };
    sweep(false)?;
    sweep(true)?;
    let (mut plain, mut warped) = (Vec::new(), Vec::new());
    for _ in 0..rounds {
        plain.push((0..4).map(|_| sweep(false)).sum::<Result<f64, _>>()? / 4.0);
        warped.push((0..4).map(|_| sweep(true)).sum::<Result<f64, _>>()? / 4.0);
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (p, w) = (median(&mut plain), median(&mut warped));
    println!(
        "{size}x{size} Gray8, N = {planes}, {backend:?}: push {p:.3} ms/frame, push_warped {w:.3} ms/frame (+{:.3} ms, {:.0} vs {:.0} frames/s)",
        w - p,
        1e3 / p,
        1e3 / w
    );
    Ok(())
}
