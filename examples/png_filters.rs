//! Encoding time and size of a `stack` output folder's PNGs under each PNG
//! row filter (docs/performance.md, "The allocator, the output filters and
//! the batch size": why the outputs are Paeth-filtered).
//!
//!     cargo run --release --example png_filters -- OUT
//!
//! OUT is a folder `allfocus stack` wrote; each of its aif.png (absent for
//! 16-bit input, whose AIF is a TIFF), height.png and index.png is encoded 30
//! times per filter, in its own pixel format, at the fast compression level
//! the outputs use, and the median time and the size are printed.
use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use image::{ColorType, ExtendedColorType, ImageEncoder};
use std::time::Instant;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let dir = std::env::args().nth(1).ok_or("usage: png_filters OUT")?;
    for name in ["aif.png", "height.png", "index.png"] {
        let path = format!("{dir}/{name}");
        if !std::path::Path::new(&path).exists() {
            println!("{name:12} (none)");
            continue;
        }
        let img = image::open(&path)?;
        let (w, h) = (img.width(), img.height());
        let (bytes, color): (Vec<u8>, _) = match img.color() {
            ColorType::L16 => {
                let v = img.to_luma16().into_raw();
                let bytes = v.iter().flat_map(|p| p.to_ne_bytes()).collect();
                (bytes, ExtendedColorType::L16)
            }
            ColorType::Rgb8 => (img.to_rgb8().into_raw(), ExtendedColorType::Rgb8),
            _ => (img.to_luma8().into_raw(), ExtendedColorType::L8),
        };
        let filters = [
            ("adaptive", FilterType::Adaptive),
            ("paeth", FilterType::Paeth),
            ("avg", FilterType::Avg),
            ("up", FilterType::Up),
            ("sub", FilterType::Sub),
            ("none", FilterType::NoFilter),
        ];
        for (filter_name, filter) in filters {
            let mut times = Vec::new();
            let mut size = 0;
            for _ in 0..30 {
                let mut out = Vec::new();
                let t = Instant::now();
                PngEncoder::new_with_quality(&mut out, CompressionType::Fast, filter)
                    .write_image(&bytes, w, h, color)?;
                times.push(t.elapsed().as_secs_f64() * 1e3);
                size = out.len();
            }
            times.sort_by(f64::total_cmp);
            println!(
                "{name:12} {filter_name:9} {:.3} ms {size} B",
                times[times.len() / 2]
            );
        }
    }
    Ok(())
}
