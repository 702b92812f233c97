//! Which per-pixel confidence ranks the depth error best (docs/accuracy.md,
//! "The confidence map"): the focus curve of every pixel over the sweep, the
//! refined depth against the simulator's truth, and the RMSE of the top 50 %
//! and 80 % of pixels ranked by each candidate.
//!
//! `allfocus simulate --scene surface --frame 2 --size 512x512 --out SIM`, then
//! `cargo run --release --example confidence_probe -- SIM [AREA_RADIUS]`.
use allfocus::io::{list_images, read_image, read_tiff_f32};
use allfocus::stack::peak_offset;
use allfocus::{Backend, FocusParams, PixelFormat, StackConfig, Stacker};

fn main() {
    let dir = std::path::PathBuf::from(std::env::args().nth(1).unwrap());
    let a: u32 = std::env::args()
        .nth(2)
        .map(|s| s.parse().unwrap())
        .unwrap_or(7);
    let files: Vec<_> = list_images(&dir)
        .unwrap()
        .into_iter()
        .filter(|p| {
            p.file_name()
                .unwrap()
                .to_string_lossy()
                .starts_with("frame_")
        })
        .collect();
    let n = files.len();
    let truth: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("truth.json")).unwrap()).unwrap();
    let swing = truth["swing_um"].as_f64().unwrap() as f32;
    let (w, h, td) = read_tiff_f32(dir.join("truth_depth.tif")).unwrap();
    let mask = read_image(dir.join("truth_mask.png")).unwrap();
    let maskv: Vec<bool> = match mask.pixels() {
        allfocus::Pixels::Gray8(v) => v.iter().map(|&m| m > 0).collect(),
        _ => panic!(),
    };
    let px = (w * h) as usize;
    let mut curves = vec![0u32; px * n];
    let cfg = StackConfig::new(w, h, PixelFormat::Gray8, 1).with_focus(FocusParams {
        dispersion_radius: 1,
        area_radius: a,
    });
    let mut s = Stacker::new(cfg, Backend::Cpu).unwrap();
    for (k, f) in files.iter().enumerate() {
        let fr = read_image(f).unwrap();
        s.push(&fr, 0).unwrap();
        let r = s.finish().unwrap();
        for i in 0..px {
            curves[i * n + k] = r.peak[i];
        }
    }
    let d = swing / n as f32;
    let mut rows: Vec<(f32, [f32; 6])> = Vec::new();
    for i in 0..px {
        if !maskv[i] {
            continue;
        }
        let c = &curves[i * n..(i + 1) * n];
        let (mut kb, mut best) = (0, 0);
        for (k, &v) in c.iter().enumerate() {
            if v > best {
                best = v;
                kb = k;
            }
        }
        let (l, r) = if kb > 0 && kb + 1 < n {
            (c[kb - 1], c[kb + 1])
        } else {
            (0, 0)
        };
        let off = if kb > 0 && kb + 1 < n {
            peak_offset(l, best, r)
        } else {
            0.0
        };
        let z = (kb as f32 + off) * d;
        let err = z - td[i];
        let mean = c.iter().map(|&v| v as f64).sum::<f64>() / n as f64;
        let c0 = (1.0 - mean / best.max(1) as f64) as f32;
        let ln = |v: u32| (v.max(1) as f32).ln();
        let curv = -(ln(l) - 2.0 * ln(best) + ln(r));
        let sharp = 1.0 - (l.max(r) as f32) / best.max(1) as f32;
        let minv = *c.iter().min().unwrap() as f32;
        let c3 = 1.0 - minv / best.max(1) as f32;
        // second peak: max outside kb±3
        let mut second = 0u32;
        for (k, &v) in c.iter().enumerate() {
            if (k as isize - kb as isize).abs() > 3 {
                second = second.max(v);
            }
        }
        let c4 = 1.0 - second as f32 / best.max(1) as f32;
        let c5 = curv * c0;
        rows.push((err, [c0, curv, sharp, c3, c4, c5]));
    }
    let rmse = |v: &[(f32, [f32; 6])]| {
        (v.iter().map(|r| (r.0 as f64).powi(2)).sum::<f64>() / v.len() as f64).sqrt()
    };
    println!("{} pixels, all RMSE {:.4} µm", rows.len(), rmse(&rows));
    for (j, name) in [
        "1-mean/max",
        "log curvature",
        "1-max(l,r)/c",
        "1-min/max",
        "1-second/max",
        "curv*c0",
    ]
    .iter()
    .enumerate()
    {
        let mut v = rows.clone();
        v.sort_by(|a, b| b.1[j].partial_cmp(&a.1[j]).unwrap());
        let top = &v[..v.len() / 2];
        let top80 = &v[..v.len() * 8 / 10];
        println!(
            "{name:>16}: top 50 % {:.4}  top 80 % {:.4}  ratio {:.2}",
            rmse(top),
            rmse(top80),
            rmse(&rows) / rmse(top)
        );
    }
}
