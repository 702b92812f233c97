//! Criterion benchmark of reading one 512×512 grey PNG frame (file read,
//! inflate, row filters) for each serial row filter: `cargo bench --bench
//! png`, and with `ALLFOCUS_SIMD=baseline` for the four-row path instead of
//! the AVX2 wavefront (docs/performance.md).

use std::path::PathBuf;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};

const SIZE: u32 = 512;

/// A textured 512² frame written with one filter on every row.
fn write_frame(filter: png::Filter, name: &str) -> PathBuf {
    let mut seed = 0x9E3779B97F4A7C15u64;
    let data: Vec<u8> = (0..SIZE * SIZE)
        .map(|i| {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            // Smooth ramps plus noise, as a camera frame: it compresses.
            ((i % SIZE) as u8 / 2).wrapping_add((seed >> 60) as u8)
        })
        .collect();
    let mut file = Vec::new();
    let mut enc = png::Encoder::new(&mut file, SIZE, SIZE);
    enc.set_color(png::ColorType::Grayscale);
    enc.set_depth(png::BitDepth::Eight);
    enc.set_filter(filter);
    enc.write_header()
        .and_then(|mut w| w.write_image_data(&data))
        .expect("encodes");
    let path =
        std::env::temp_dir().join(format!("allfocus-bench-{}-{name}.png", std::process::id()));
    std::fs::write(&path, file).expect("writes the frame");
    path
}

fn read(c: &mut Criterion) {
    let mut group = c.benchmark_group("read_png_512");
    group.throughput(Throughput::Elements((SIZE * SIZE) as u64));
    for (filter, name) in [
        (png::Filter::Sub, "sub"),
        (png::Filter::Avg, "avg"),
        (png::Filter::Paeth, "paeth"),
    ] {
        let path = write_frame(filter, name);
        group.bench_with_input(BenchmarkId::from_parameter(name), &path, |b, path| {
            b.iter(|| allfocus::io::read_image(path).expect("decodes"))
        });
        let _ = std::fs::remove_file(&path);
    }
    group.finish();
}

criterion_group!(benches, read);
criterion_main!(benches);
