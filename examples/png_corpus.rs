//! The PNG decoding of `allfocus::io` (its fast path for 8/16-bit grey and
//! RGB, `image` for the rest) against `image` alone, over a list of files:
//! docs/performance.md, "Whole-process `stack`".
//!
//! `cargo run --release --example png_corpus -- LIST` where LIST holds one
//! PNG path per line; it prints how many decoded identically, how many
//! `image` gives in another form (alpha, palette: not compared), and fails
//! on the first difference.
use allfocus::frame::Pixels;
use image::DynamicImage as D;

fn main() {
    let list = std::env::args().nth(1).expect("usage: png_corpus LIST");
    let (mut same, mut other) = (0, 0);
    for path in std::fs::read_to_string(&list)
        .unwrap()
        .lines()
        .filter(|l| !l.is_empty())
    {
        let ours = allfocus::io::read_image(path);
        let Ok(theirs) = image::open(path) else {
            assert!(
                ours.is_err(),
                "{path}: image rejects it, allfocus decodes it"
            );
            continue;
        };
        let ours = ours.unwrap_or_else(|e| panic!("{path}: image decodes it, allfocus: {e}"));
        let equal = match (ours.pixels(), &theirs) {
            (Pixels::Gray8(v), D::ImageLuma8(b)) => v == b.as_raw(),
            (Pixels::Gray16(v), D::ImageLuma16(b)) => v == b.as_raw(),
            (Pixels::Rgb8(v), D::ImageRgb8(b)) => v == b.as_raw(),
            _ => {
                other += 1;
                continue;
            }
        };
        assert!(equal, "{path}: the pixels differ");
        same += 1;
    }
    println!("{same} files decoded identically, {other} in another form (not compared)");
}
