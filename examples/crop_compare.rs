//! Side-by-side crops of several images of the same scene, for looking at
//! results beside each other at full size (docs/accuracy.md's pin crops):
//!
//! `cargo run --release --example crop_compare -- OUT.png X Y W H IMAGE...`
//!
//! Each image's rectangle (X, Y, W, H) in its own pixels, left to right, 8 px
//! apart on white; grey images are shown as RGB, 16-bit ones scaled to 8.

use allfocus::io::{read_image, write_png};
use allfocus::{Frame, Pixels};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.len() < 6 {
        return Err("usage: crop_compare OUT.png X Y W H IMAGE...".into());
    }
    let n: Vec<u32> = args[1..5]
        .iter()
        .map(|a| a.parse())
        .collect::<Result<_, _>>()?;
    let (x0, y0, w, h) = (n[0], n[1], n[2], n[3]);
    let images = &args[5..];
    const GAP: u32 = 8;
    let total_w = images.len() as u32 * (w + GAP) - GAP;
    let mut out = vec![255u8; (total_w * h * 3) as usize];
    for (k, path) in images.iter().enumerate() {
        let img = read_image(path)?;
        if x0 + w > img.width() || y0 + h > img.height() {
            return Err(format!(
                "{path}: the rectangle is outside its {}x{}",
                img.width(),
                img.height()
            )
            .into());
        }
        let rgb = |i: usize| -> [u8; 3] {
            match img.pixels() {
                Pixels::Gray8(v) => [v[i]; 3],
                Pixels::Gray16(v) => [(v[i] >> 8) as u8; 3],
                Pixels::Rgb8(v) => [v[3 * i], v[3 * i + 1], v[3 * i + 2]],
            }
        };
        let ox = k as u32 * (w + GAP);
        for y in 0..h {
            for x in 0..w {
                let src = ((y0 + y) * img.width() + x0 + x) as usize;
                let dst = ((y * total_w + ox + x) * 3) as usize;
                out[dst..dst + 3].copy_from_slice(&rgb(src));
            }
        }
    }
    write_png(args[0].as_str(), &Frame::rgb8(total_w, h, out)?)?;
    Ok(())
}
