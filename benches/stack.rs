//! Criterion benchmarks of a whole sweep (push N frames + finish) on both
//! backends at 512², 1024² and 2048² × 30 planes, throughput in pixels×planes.
//! `cargo bench --bench stack`; GPU cases are skipped without an adapter.

use std::sync::Arc;

use allfocus::gpu::{GpuContext, GpuOptions};
use allfocus::{Backend, Frame, PixelFormat, StackConfig, Stacker};
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};

const PLANES: usize = 30;

/// A textured surface that comes into focus across the sweep (seeded).
fn frames(size: u32) -> Vec<Frame> {
    let n = (size * size) as usize;
    let mut seed = 0x9E3779B97F4A7C15u64;
    let texture: Vec<u8> = (0..n)
        .map(|_| {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed >> 56) as u8
        })
        .collect();
    (0..PLANES)
        .map(|k| {
            let v = texture
                .iter()
                .enumerate()
                .map(|(i, &t)| {
                    let focus = ((i % size as usize) * PLANES / size as usize) as i32;
                    let blur = (focus - k as i32).unsigned_abs().min(8);
                    (128 + (t as i32 - 128) / (1 + blur as i32)) as u8
                })
                .collect();
            Frame::gray8(size, size, v).expect("valid frame")
        })
        .collect()
}

fn sweep(s: &mut Stacker, frames: &[Frame]) {
    for (k, f) in frames.iter().enumerate() {
        s.push(f, k).expect("push");
    }
    std::hint::black_box(s.finish().expect("finish"));
}

fn bench(c: &mut Criterion) {
    let gpu = GpuContext::new().ok().map(Arc::new);
    if gpu.is_none() {
        eprintln!("SKIP gpu benchmarks: no GPU adapter");
    }
    let mut group = c.benchmark_group("sweep");
    group.sample_size(10);
    for size in [512u32, 1024, 2048] {
        let frames = frames(size);
        let config = StackConfig::new(size, size, PixelFormat::Gray8, PLANES);
        group.throughput(Throughput::Elements(
            size as u64 * size as u64 * PLANES as u64,
        ));
        let mut cpu = Stacker::new(config, Backend::Cpu).expect("cpu stacker");
        group.bench_with_input(BenchmarkId::new("cpu", size), &frames, |b, f| {
            b.iter(|| sweep(&mut cpu, f))
        });
        if let Some(ctx) = &gpu {
            match Stacker::with_gpu(config, ctx.clone(), GpuOptions::default()) {
                Ok(mut g) => {
                    group.bench_with_input(BenchmarkId::new("gpu", size), &frames, |b, f| {
                        b.iter(|| sweep(&mut g, f))
                    });
                }
                Err(e) => eprintln!("SKIP gpu {size}: {e}"),
            };
        }
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
