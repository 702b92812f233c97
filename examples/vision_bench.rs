//! Times the `vision` functions that docs/performance.md compares with
//! OpenCV, on PNG files that `scripts/opencv_compare.py` writes, and prints
//! JSON (medians in ms and the results, for the script's agreement check):
//!
//! ```text
//! cargo run --release --example vision_bench -- DIR [REPEATS]
//! ```
//!
//! DIR holds `ncc_image.png`, `ncc_template.png`, `circles.png`,
//! `components.png` and `params.json` (the circle search range). Without
//! DIR's files it makes its own: a 1024² random texture with a 32² template
//! cut from it.
use allfocus::vision::*;
use std::path::Path;
use std::time::Instant;

fn median_ms(repeats: usize, mut f: impl FnMut()) -> f64 {
    f(); // warm-up
    let mut t: Vec<f64> = (0..repeats)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    t.sort_by(|a, b| a.total_cmp(b));
    t[t.len() / 2]
}

fn load(dir: &Path, name: &str) -> Option<GrayImage> {
    image::open(dir.join(name)).ok().map(|i| i.to_luma8())
}

fn texture(w: u32, h: u32) -> GrayImage {
    let mut rng = allfocus::sim::rng::Rng::new(7);
    let noise = GrayImage::from_fn(w, h, |_, _| image::Luma([(rng.next_u64() >> 56) as u8]));
    imageproc::filter::gaussian_blur_f32(&noise, 2.0)
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let dir = Path::new(args.get(1).map(String::as_str).unwrap_or("."));
    let repeats: usize = args
        .get(2)
        .and_then(|s| s.parse().ok())
        .unwrap_or(11)
        .max(1);
    let img = load(dir, "ncc_image.png").unwrap_or_else(|| texture(1024, 1024));
    let tpl = load(dir, "ncc_template.png")
        .unwrap_or_else(|| image::imageops::crop_imm(&img, 613, 287, 32, 32).to_image());
    let params: serde_json::Value = std::fs::read_to_string(dir.join("params.json"))
        .ok()
        .and_then(|s| serde_json::from_str(&s).ok())
        .unwrap_or(serde_json::json!({}));
    let num = |k: &str, d: f64| params.get(k).and_then(|v| v.as_f64()).unwrap_or(d);

    let mut out = serde_json::Map::new();
    out.insert("threads".into(), rayon::current_num_threads().into());

    // NCC.
    let mut map = None;
    let t = median_ms(repeats, || {
        map = Some(match_template_ncc(&img, &tpl, None).unwrap())
    });
    let map = map.unwrap();
    let m = best_match(&map).unwrap();
    out.insert(
        "ncc".into(),
        serde_json::json!({
            "image": [img.width(), img.height()], "template": [tpl.width(), tpl.height()],
            "median_ms": t, "best": [m.x, m.y], "score": m.score, "subpixel": m.subpixel,
        }),
    );

    // imageproc's own (non-zero-mean) normalised cross-correlation, once:
    // the reason `match_template_ncc` is hand-written.
    let s = Instant::now();
    let _ = imageproc::template_matching::match_template(
        &img,
        &tpl,
        imageproc::template_matching::MatchTemplateMethod::CrossCorrelationNormalized,
    );
    out.insert(
        "imageproc_match_template_ms".into(),
        (s.elapsed().as_secs_f64() * 1e3).into(),
    );

    // Hough circles.
    if let Some(c) = load(dir, "circles.png") {
        let hp = HoughParams {
            min_radius_px: num("min_radius", 10.0),
            max_radius_px: num("max_radius", 80.0),
            min_dist_px: num("min_dist", 20.0),
            ..HoughParams::default()
        };
        let mut found = Vec::new();
        let t = median_ms(repeats, || found = hough_circles(&c, &hp).unwrap());
        let list: Vec<_> = found
            .iter()
            .map(|c| serde_json::json!([c.center[0], c.center[1], c.radius, c.support]))
            .collect();
        out.insert(
            "hough".into(),
            serde_json::json!({ "median_ms": t, "circles": list }),
        );
    }

    // Connected components with statistics.
    if let Some(b) = load(dir, "components.png") {
        let mut comps = None;
        let t = median_ms(repeats, || {
            comps = Some(label_components(&b, Connectivity::Eight))
        });
        let comps = comps.unwrap();
        let mut areas: Vec<u64> = comps.regions.iter().map(|r| r.area).collect();
        areas.sort_unstable();
        out.insert(
            "components".into(),
            serde_json::json!({ "median_ms": t, "count": comps.regions.len(), "areas": areas }),
        );
    }
    println!("{}", serde_json::Value::Object(out));
}
