//! `vision` on hand-made images with known answers, against slow
//! obviously-correct versions, and on the simulator's microhand scene.

use allfocus::frame::Frame;
use allfocus::vision::*;
use allfocus::Error;

mod common;
use common::{Draw, Rng};

// ---------------------------------------------------------------------------
// Helpers: a small deterministic generator and drawing.

fn filled(w: u32, h: u32, v: u8) -> GrayImage {
    GrayImage::from_pixel(w, h, image::Luma([v]))
}

fn random_image(w: u32, h: u32, seed: u64) -> GrayImage {
    let mut r = Rng::new(seed);
    GrayImage::from_fn(w, h, |_, _| image::Luma([r.below(256) as u8]))
}

/// Anti-aliased disc: fraction of each pixel inside the circle, by 4×4
/// supersampling, blends `inside` over the image.
fn draw_disc(img: &mut GrayImage, c: [f64; 2], r: f64, inside: u8) {
    for y in 0..img.height() {
        for x in 0..img.width() {
            let mut n = 0;
            for sy in 0..4 {
                for sx in 0..4 {
                    let px = x as f64 - 0.375 + sx as f64 * 0.25;
                    let py = y as f64 - 0.375 + sy as f64 * 0.25;
                    if (px - c[0]).hypot(py - c[1]) <= r {
                        n += 1;
                    }
                }
            }
            if n > 0 {
                let f = n as f64 / 16.0;
                let p = img.get_pixel_mut(x, y);
                p[0] = (p[0] as f64 * (1.0 - f) + inside as f64 * f).round() as u8;
            }
        }
    }
}

fn draw_rect(img: &mut GrayImage, x0: u32, y0: u32, x1: u32, y1: u32, v: u8) {
    for y in y0..=y1 {
        for x in x0..=x1 {
            img.put_pixel(x, y, image::Luma([v]));
        }
    }
}

fn add_noise(img: &mut GrayImage, sd: f64, seed: u64) {
    let mut r = Rng::new(seed);
    for p in img.iter_mut() {
        *p = (*p as f64 + sd * f64::from(r.gauss()))
            .round()
            .clamp(0.0, 255.0) as u8;
    }
}

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

// ---------------------------------------------------------------------------
// Conversion, thresholds, background.

#[test]
fn to_gray8_scales_each_format() {
    let f = Frame::gray16(3, 1, vec![0, 32768, 65535]).unwrap();
    assert_eq!(to_gray8(&f).as_raw(), &vec![0, 128, 255]);
    let f12 = Frame::gray16(3, 1, vec![0, 2048, 5000]).unwrap();
    assert_eq!(
        to_gray8_scaled(&f12, 4095).unwrap().as_raw(),
        &vec![0, 128, 255]
    );
    assert!(to_gray8_scaled(&f12, 0).is_err());
    let rgb = Frame::rgb8(2, 1, vec![255, 0, 0, 10, 200, 30]).unwrap();
    let g = to_gray8(&rgb);
    assert_eq!(
        g.as_raw(),
        &vec![
            allfocus::frame::luma(255, 0, 0),
            allfocus::frame::luma(10, 200, 30)
        ]
    );
    let g8 = Frame::gray8(2, 2, vec![1, 2, 3, 4]).unwrap();
    assert_eq!(to_gray8(&g8).as_raw(), &vec![1, 2, 3, 4]);
}

/// Otsu by its definition: the level maximising the between-class variance
/// w0·w1·(μ0 − μ1)², classes `<= t` and `> t`.
fn between_class_variance(img: &GrayImage, t: u8) -> f64 {
    let (mut n0, mut s0, mut n1, mut s1) = (0.0, 0.0, 0.0, 0.0);
    for &p in img.iter() {
        if p <= t {
            n0 += 1.0;
            s0 += p as f64;
        } else {
            n1 += 1.0;
            s1 += p as f64;
        }
    }
    if n0 == 0.0 || n1 == 0.0 {
        return 0.0;
    }
    n0 * n1 * (s0 / n0 - s1 / n1).powi(2)
}

#[test]
fn otsu_maximises_between_class_variance() {
    for seed in 1..6u64 {
        let mut img = filled(40, 30, 60);
        draw_rect(&mut img, 5 + seed as u32, 4, 25, 20, 190);
        add_noise(&mut img, 12.0, seed);
        let t = otsu_level(&img);
        let best = (0..=255u8)
            .map(|t| between_class_variance(&img, t))
            .fold(0.0, f64::max);
        assert!(
            (between_class_variance(&img, t) - best).abs() <= 1e-9 * best,
            "seed {seed}: level {t} is not the variance maximum"
        );
        assert!((60..190).contains(&t), "level {t}");
    }
    // Noise-free two levels: binarize splits them exactly.
    let mut img = filled(20, 10, 50);
    draw_rect(&mut img, 3, 2, 9, 7, 200);
    let t = otsu_level(&img);
    let b = binarize(&img, t, Polarity::Bright);
    assert_eq!(b.iter().filter(|&&p| p == 255).count(), 7 * 6);
    let d = binarize(&img, t, Polarity::Dark);
    assert!(
        b.iter().zip(d.iter()).all(|(&a, &c)| a ^ c == 255),
        "Dark is the complement of Bright"
    );
    assert_eq!(otsu_level(&GrayImage::new(0, 0)), 0);
    assert_eq!(otsu_level(&filled(5, 5, 77)), 0);
}

#[test]
fn binarize_fixed_level_sides() {
    let img = GrayImage::from_raw(4, 1, vec![9, 10, 11, 255]).unwrap();
    assert_eq!(
        binarize(&img, 10, Polarity::Dark).as_raw(),
        &vec![255, 255, 0, 0]
    );
    assert_eq!(
        binarize(&img, 10, Polarity::Bright).as_raw(),
        &vec![0, 0, 255, 255]
    );
    assert_eq!(binarize(&GrayImage::new(0, 0), 10, Polarity::Dark).len(), 0);
}

#[test]
fn background_subtraction_marks_the_change() {
    let bg = random_image(30, 20, 7);
    let mut img = bg.clone();
    for (x, y) in [(3, 4), (10, 10), (29, 19)] {
        let p = img.get_pixel_mut(x, y);
        p[0] = p[0].wrapping_add(128);
    }
    // A change at the threshold itself is not foreground.
    let p = img.get_pixel_mut(0, 0);
    p[0] = if p[0] >= 20 { p[0] - 20 } else { p[0] + 20 };
    let fg = subtract_background(&img, &bg, 20).unwrap();
    let on: Vec<(u32, u32)> = fg
        .enumerate_pixels()
        .filter(|p| p.2[0] == 255)
        .map(|p| (p.0, p.1))
        .collect();
    assert_eq!(on, vec![(3, 4), (10, 10), (29, 19)]);
    assert!(matches!(
        subtract_background(&img, &random_image(30, 21, 1), 5),
        Err(Error::SizeMismatch { .. })
    ));
}

// ---------------------------------------------------------------------------
// Morphology against the definition.

fn naive_morph(img: &GrayImage, r: i64, erode: bool) -> GrayImage {
    let (w, h) = (img.width() as i64, img.height() as i64);
    GrayImage::from_fn(img.width(), img.height(), |x, y| {
        let mut all = true;
        let mut any = false;
        for dy in -r..=r {
            for dx in -r..=r {
                let (nx, ny) = (x as i64 + dx, y as i64 + dy);
                // Outside: foreground for erosion, background for dilation.
                let v = if nx < 0 || ny < 0 || nx >= w || ny >= h {
                    erode
                } else {
                    img.get_pixel(nx as u32, ny as u32)[0] != 0
                };
                all &= v;
                any |= v;
            }
        }
        image::Luma([if (erode && all) || (!erode && any) {
            255
        } else {
            0
        }])
    })
}

#[test]
fn erode_dilate_match_the_definition() {
    for seed in 1..5u64 {
        let mut r = Rng::new(seed);
        let img = GrayImage::from_fn(23, 17, |_, _| {
            image::Luma([if r.below(3) > 0 { 255 } else { 0 }])
        });
        for radius in 0..4u8 {
            assert_eq!(
                erode(&img, radius),
                naive_morph(&img, radius as i64, true),
                "erode r={radius}"
            );
            assert_eq!(
                dilate(&img, radius),
                naive_morph(&img, radius as i64, false),
                "dilate r={radius}"
            );
        }
    }
    let dot = {
        let mut i = GrayImage::new(9, 9);
        i.put_pixel(4, 4, image::Luma([255]));
        i
    };
    assert_eq!(dilate(&dot, 2).iter().filter(|&&p| p == 255).count(), 25);
    assert_eq!(erode(&dilate(&dot, 2), 2), dot);
    assert_eq!(erode(&GrayImage::new(0, 3), 1).dimensions(), (0, 3));
    assert_eq!(dilate(&GrayImage::new(1, 1), 3).as_raw(), &vec![0]);
    assert!(dilate(&GrayImage::new(7, 5), 2).iter().all(|&p| p == 0));
    assert!(erode(&filled(7, 5, 9), 2).iter().all(|&p| p == 255));
    assert!(erode(&GrayImage::new(7, 5), 0).iter().all(|&p| p == 0));
}

// ---------------------------------------------------------------------------
// Connected components.

/// Flood fill in raster order: the reference labelling.
fn naive_labels(img: &GrayImage, eight: bool) -> Vec<u32> {
    let (w, h) = (img.width() as i64, img.height() as i64);
    let mut lab = vec![0u32; (w * h) as usize];
    let mut next = 0;
    for y in 0..h {
        for x in 0..w {
            if img.get_pixel(x as u32, y as u32)[0] == 0 || lab[(y * w + x) as usize] != 0 {
                continue;
            }
            next += 1;
            let mut stack = vec![(x, y)];
            lab[(y * w + x) as usize] = next;
            while let Some((cx, cy)) = stack.pop() {
                for dy in -1..=1i64 {
                    for dx in -1..=1i64 {
                        if (dx == 0 && dy == 0) || (!eight && dx != 0 && dy != 0) {
                            continue;
                        }
                        let (nx, ny) = (cx + dx, cy + dy);
                        if nx < 0 || ny < 0 || nx >= w || ny >= h {
                            continue;
                        }
                        let i = (ny * w + nx) as usize;
                        if lab[i] == 0 && img.get_pixel(nx as u32, ny as u32)[0] != 0 {
                            lab[i] = next;
                            stack.push((nx, ny));
                        }
                    }
                }
            }
        }
    }
    lab
}

#[test]
fn components_match_flood_fill() {
    for seed in 1..6u64 {
        let mut r = Rng::new(seed);
        let img = GrayImage::from_fn(41, 29, |_, _| {
            image::Luma([if r.below(5) < 2 {
                1 + r.below(255) as u8
            } else {
                0
            }])
        });
        for (conn, eight) in [(Connectivity::Four, false), (Connectivity::Eight, true)] {
            let c = label_components(&img, conn);
            let want = naive_labels(&img, eight);
            assert_eq!(c.labels, want, "seed {seed} {conn:?}");
            let n = want.iter().copied().max().unwrap_or(0) as usize;
            assert_eq!(c.regions.len(), n);
            for reg in &c.regions {
                let px: Vec<(u32, u32)> = (0..want.len())
                    .filter(|&i| want[i] == reg.label)
                    .map(|i| ((i % 41) as u32, (i / 41) as u32))
                    .collect();
                assert_eq!(reg.area, px.len() as u64);
                let cx = px.iter().map(|p| p.0 as f64).sum::<f64>() / px.len() as f64;
                let cy = px.iter().map(|p| p.1 as f64).sum::<f64>() / px.len() as f64;
                assert!((reg.centroid[0] - cx).abs() < 1e-9 && (reg.centroid[1] - cy).abs() < 1e-9);
                let x0 = px.iter().map(|p| p.0).min().unwrap();
                let y1 = px.iter().map(|p| p.1).max().unwrap();
                assert_eq!(reg.bbox[0], x0);
                assert_eq!(reg.bbox[3], y1);
                assert_eq!(reg.leftmost[0], x0);
                assert_eq!(c.label_at(reg.leftmost[0], reg.leftmost[1]), reg.label);
                assert_eq!(c.label_at(reg.bottommost[0], reg.bottommost[1]), reg.label);
                assert_eq!(reg.bottommost[1], y1);
            }
        }
    }
}

#[test]
fn components_of_known_shapes() {
    let mut img = GrayImage::new(30, 20);
    draw_rect(&mut img, 2, 3, 6, 8, 255); // 5×6
    draw_rect(&mut img, 10, 0, 29, 1, 255); // 20×2 at the top border
                                            // Two pixels touching at a corner: one component with 8, two with 4.
    img.put_pixel(20, 10, image::Luma([255]));
    img.put_pixel(21, 11, image::Luma([255]));
    // A plus sign: extremes are its arm ends.
    for d in 0..5 {
        img.put_pixel(3 + d, 15, image::Luma([255]));
        img.put_pixel(5, 13 + d, image::Luma([255]));
    }
    let c8 = label_components(&img, Connectivity::Eight);
    let c4 = label_components(&img, Connectivity::Four);
    assert_eq!(c8.regions.len(), 4);
    assert_eq!(c4.regions.len(), 5);
    // Labels in raster order of first pixel: the top bar first.
    let bar = &c8.regions[0];
    assert_eq!((bar.area, bar.bbox), (40, [10, 0, 29, 1]));
    assert!(bar.touches_border(30, 20));
    let rect = &c8.regions[1];
    assert_eq!(
        (rect.area, rect.bbox, rect.centroid),
        (30, [2, 3, 6, 8], [4.0, 5.5])
    );
    assert!(!rect.touches_border(30, 20));
    // Ties on the left column: the row nearest the centroid row 5.5 → 5.
    assert_eq!(rect.leftmost, [2, 5]);
    assert_eq!(rect.topmost, [4, 3]);
    let plus = c8.regions.iter().find(|r| r.area == 9).unwrap();
    assert_eq!(
        (plus.leftmost, plus.rightmost, plus.topmost, plus.bottommost),
        ([3, 15], [7, 15], [5, 13], [5, 17])
    );
    assert_eq!(c8.largest().unwrap().area, 40);
    let e = label_components(&GrayImage::new(0, 0), Connectivity::Eight);
    assert!(e.regions.is_empty() && e.labels.is_empty() && e.largest().is_none());
    assert!(label_components(&GrayImage::new(1, 1), Connectivity::Four)
        .regions
        .is_empty());
    // Every pixel its own component (imageproc's labelling panics here).
    let one = label_components(&filled(1, 1, 7), Connectivity::Eight);
    assert_eq!((one.regions.len(), one.labels.clone()), (1, vec![1]));
    let checker = GrayImage::from_fn(9, 7, |x, y| {
        image::Luma([if (x + y) % 2 == 0 { 255 } else { 0 }])
    });
    assert_eq!(
        label_components(&checker, Connectivity::Four).regions.len(),
        32
    );
    assert_eq!(
        label_components(&checker, Connectivity::Eight)
            .regions
            .len(),
        1
    );
}

// ---------------------------------------------------------------------------
// NCC.

fn assert_maps_close(a: &NccMap, b: &NccMap, tol: f32) {
    assert_eq!(
        (a.x0, a.y0, a.width, a.height),
        (b.x0, b.y0, b.width, b.height)
    );
    let worst = a
        .scores
        .iter()
        .zip(&b.scores)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max);
    assert!(worst <= tol, "fast and naive NCC differ by {worst}");
}

#[test]
fn ncc_matches_the_naive_definition() {
    // Widths that are and are not multiples of the vector blocks.
    for (seed, (w, h, tw, th)) in [
        (150, 40, 7, 5),
        (70, 33, 16, 16),
        (300, 20, 32, 9),
        (9, 9, 9, 9),
        (40, 12, 1, 1),
    ]
    .into_iter()
    .enumerate()
    {
        let img = random_image(w, h, seed as u64 + 11);
        let tpl = random_image(tw, th, seed as u64 + 99);
        let fast = match_template_ncc(&img, &tpl, None).unwrap();
        let slow = match_template_ncc_naive(&img, &tpl, None).unwrap();
        assert_maps_close(&fast, &slow, 1e-4);
        assert!(fast.scores.iter().all(|s| (-1.0..=1.0).contains(s)));
    }
    // Low-contrast image and template: the exact sums keep the precision.
    let mut img = filled(120, 30, 100);
    add_noise(&mut img, 1.5, 3);
    let mut tpl = filled(12, 10, 50);
    add_noise(&mut tpl, 1.0, 4);
    assert_maps_close(
        &match_template_ncc(&img, &tpl, None).unwrap(),
        &match_template_ncc_naive(&img, &tpl, None).unwrap(),
        1e-4,
    );
    // A window, clipped to the image.
    let img = random_image(90, 60, 5);
    let tpl = random_image(11, 13, 6);
    let win = Some(Rect::new(50, 20, 100, 100));
    let fast = match_template_ncc(&img, &tpl, win).unwrap();
    assert_eq!(
        (fast.x0, fast.y0, fast.width, fast.height),
        (50, 20, 30, 28)
    );
    assert_maps_close(
        &fast,
        &match_template_ncc_naive(&img, &tpl, win).unwrap(),
        1e-4,
    );
    assert_eq!(fast.score_at(50, 20), Some(fast.scores[0]));
    assert_eq!(fast.score_at(49, 20), None);
}

/// Every compiled kernel (the variable caps the one picked at run time;
/// another test running meanwhile merely gets another correct kernel).
#[test]
fn ncc_every_simd_level_matches_the_definition() {
    let img = random_image(333, 41, 77);
    let tpl = random_image(19, 11, 78);
    let slow = match_template_ncc_naive(&img, &tpl, None).unwrap();
    for level in ["baseline", "avx2", "avx512"] {
        std::env::set_var("ALLFOCUS_SIMD", level);
        let fast = match_template_ncc(&img, &tpl, None);
        std::env::remove_var("ALLFOCUS_SIMD");
        assert_maps_close(&fast.unwrap(), &slow, 1e-4);
    }
}

#[test]
fn ncc_finds_a_shifted_template() {
    let img = random_image(200, 150, 42);
    let (tx, ty) = (123, 77);
    let tpl = image::imageops::crop_imm(&img, tx, ty, 24, 20).to_image();
    let m = best_match(&match_template_ncc(&img, &tpl, None).unwrap()).unwrap();
    assert_eq!((m.x, m.y), (tx, ty));
    assert!((m.score - 1.0).abs() < 1e-5);
    // Brightness and contrast changes do not move it (zero-mean, normalised).
    let mut img2 = img.clone();
    img2.iter_mut().for_each(|p| *p = (*p / 2) + 40);
    let m2 = best_match(&match_template_ncc(&img2, &tpl, None).unwrap()).unwrap();
    assert_eq!((m2.x, m2.y), (tx, ty));
    assert!(m2.score > 0.99);
    // Inside a window around it, and not when the window excludes it.
    let w = Rect::new(100, 60, 60, 50);
    assert_eq!(
        best_match(&match_template_ncc(&img, &tpl, Some(w)).unwrap()).map(|m| (m.x, m.y)),
        Some((tx, ty))
    );
    let far = best_match(&match_template_ncc(&img, &tpl, Some(Rect::new(0, 0, 60, 60))).unwrap())
        .unwrap();
    assert!(far.score < 0.6);
}

#[test]
fn ncc_subpixel_locates_a_blob() {
    let blob = |cx: f64, cy: f64, w: u32, h: u32| {
        GrayImage::from_fn(w, h, |x, y| {
            let r2 = (x as f64 - cx).powi(2) + (y as f64 - cy).powi(2);
            image::Luma([(30.0 + 200.0 * (-r2 / (2.0 * 3.0f64.powi(2))).exp()).round() as u8])
        })
    };
    let tpl = blob(10.0, 10.0, 21, 21);
    for (cx, cy) in [(40.3, 25.7), (33.5, 30.0), (50.8, 21.2)] {
        let img = blob(cx, cy, 80, 60);
        let m = best_match(&match_template_ncc(&img, &tpl, None).unwrap()).unwrap();
        let p = m.locate(10.0, 10.0);
        assert!(dist(p, [cx, cy]) < 0.15, "blob at {cx},{cy} found at {p:?}");
    }
}

#[test]
fn ncc_degenerate_inputs() {
    let img = random_image(20, 20, 1);
    // Flat image patches and flat templates score 0.
    let flat = filled(30, 30, 9);
    let m = match_template_ncc(&flat, &random_image(5, 5, 2), None).unwrap();
    assert!(m.scores.iter().all(|&s| s == 0.0));
    let m = match_template_ncc(&img, &filled(4, 4, 100), None).unwrap();
    assert!(m.scores.iter().all(|&s| s == 0.0));
    for bad in [
        match_template_ncc(&img, &random_image(21, 5, 3), None),
        match_template_ncc(&img, &GrayImage::new(0, 0), None),
        match_template_ncc(&GrayImage::new(0, 0), &random_image(1, 1, 3), None),
        match_template_ncc(&img, &random_image(5, 5, 3), Some(Rect::new(18, 0, 10, 20))),
        match_template_ncc(
            &img,
            &random_image(5, 5, 3),
            Some(Rect::new(40, 40, 10, 10)),
        ),
    ] {
        assert!(matches!(bad, Err(Error::InvalidParameter(_))), "{bad:?}");
    }
    // 1×1 image and template: one placement, flat, 0.
    let one = match_template_ncc(&filled(1, 1, 5), &filled(1, 1, 5), None).unwrap();
    assert_eq!(one.scores, vec![0.0]);
    let m = best_match(&one).unwrap();
    assert_eq!((m.x, m.y, m.subpixel), (0, 0, [0.0, 0.0]));
    let empty = NccMap {
        x0: 0,
        y0: 0,
        width: 0,
        height: 0,
        scores: vec![],
        template_width: 1,
        template_height: 1,
    };
    assert!(best_match(&empty).is_none());
}

// ---------------------------------------------------------------------------
// Edges.

#[test]
fn sobel_and_canny_on_a_step() {
    let mut img = filled(20, 12, 40);
    draw_rect(&mut img, 10, 0, 19, 11, 140);
    let g = sobel_gradients(&img);
    // Columns 9 and 10 straddle the step: 4 × 100 split over both sides.
    for y in 0..12 {
        assert_eq!(g.gx[y * 20 + 9], 400.0);
        assert_eq!(g.gx[y * 20 + 10], 400.0);
        assert_eq!(g.gx[y * 20 + 5], 0.0);
        assert!(g.gy.iter().all(|&v| v == 0.0));
    }
    assert_eq!(g.magnitude(9, 3), 400.0);
    assert_eq!(g.magnitude(99, 3), 0.0);
    let e = canny(&img, 50.0, 150.0).unwrap();
    for y in 2..10 {
        let on: Vec<u32> = (0..20).filter(|&x| e.get_pixel(x, y)[0] == 255).collect();
        // The two columns beside an exact step have equal magnitude.
        assert!(
            !on.is_empty() && on.iter().all(|x| (9..=10).contains(x)),
            "row {y}: {on:?}"
        );
    }
    assert!(canny(&filled(20, 12, 40), 50.0, 150.0)
        .unwrap()
        .iter()
        .all(|&p| p == 0));
    assert!(canny(&img, 10.0, 5.0).is_err());
    assert!(canny(&img, f32::NAN, 5.0).is_err());
    assert!(canny(&img, -1.0, 5.0).is_err());
    assert_eq!(
        canny(&GrayImage::new(2, 9), 1.0, 2.0).unwrap().dimensions(),
        (2, 9)
    );
    assert!(sobel_gradients(&GrayImage::new(0, 0)).gx.is_empty());
    assert_eq!(sobel_gradients(&GrayImage::new(1, 1)).gx, vec![0.0]);
}

/// Our Canny against imageproc's (which rounds the blur to u8 and follows 6
/// of the 8 neighbours in hysteresis): the same edges to within a pixel.
#[test]
fn canny_agrees_with_imageproc() {
    let mut img = filled(160, 120, 90);
    draw_disc(&mut img, [60.0, 55.0], 30.0, 200);
    draw_rect(&mut img, 100, 20, 150, 100, 30);
    add_noise(&mut img, 4.0, 12);
    let ours = canny(&img, 30.0, 80.0).unwrap();
    let theirs = imageproc::edges::canny(&img, 30.0, 80.0);
    let near = |e: &GrayImage, x: u32, y: u32| {
        (x.saturating_sub(1)..=(x + 1).min(159))
            .any(|a| (y.saturating_sub(1)..=(y + 1).min(119)).any(|b| e.get_pixel(a, b)[0] != 0))
    };
    let frac = |a: &GrayImage, b: &GrayImage| {
        let on: Vec<(u32, u32)> = a
            .enumerate_pixels()
            .filter(|p| p.2[0] != 0)
            .map(|p| (p.0, p.1))
            .collect();
        assert!(on.len() > 300, "{} edge pixels", on.len());
        on.iter().filter(|&&(x, y)| near(b, x, y)).count() as f64 / on.len() as f64
    };
    let (a, b) = (frac(&ours, &theirs), frac(&theirs, &ours));
    assert!(
        a > 0.97 && b > 0.97,
        "ours near theirs {a}, theirs near ours {b}"
    );
}

// ---------------------------------------------------------------------------
// Line fits and segments.

#[test]
fn fit_line_recovers_known_lines() {
    let mut r = Rng::new(5);
    for angle in [0.0f64, 17.0, 45.0, 90.0, 133.0] {
        let (c, s) = (angle.to_radians().cos(), angle.to_radians().sin());
        let pts: Vec<[f64; 2]> = (0..200)
            .map(|i| {
                let t = i as f64 * 0.5 - 50.0;
                let e = 0.3 * f64::from(r.gauss());
                [10.0 + t * c - e * s, 20.0 + t * s + e * c]
            })
            .collect();
        let f = fit_line(&pts).unwrap();
        let cross = (f.direction[0] * s - f.direction[1] * c).abs();
        assert!(cross < 0.005, "angle {angle}: direction {:?}", f.direction);
        assert!(f.direction[0] >= 0.0);
        assert!((f.rms - 0.3).abs() < 0.06, "rms {}", f.rms);
        assert!(f.signed_distance([10.0, 20.0]).abs() < 0.1);
        assert!((f.normal()[0] * f.direction[0] + f.normal()[1] * f.direction[1]).abs() < 1e-12);
    }
    assert!(fit_line(&[]).is_none());
    assert!(fit_line(&[[1.0, 1.0]]).is_none());
    assert!(fit_line(&[[1.0, 1.0], [1.0, 1.0]]).is_none());
    assert!(fit_line(&[[1.0, 1.0], [f64::NAN, 1.0]]).is_none());
    let exact = fit_line(&[[0.0, 0.0], [1.0, 2.0], [2.0, 4.0]]).unwrap();
    assert!(exact.rms < 1e-12);
}

#[test]
fn fit_linear_is_ordinary_least_squares() {
    let xs: Vec<f64> = (0..50).map(|i| i as f64).collect();
    let ys: Vec<f64> = xs.iter().map(|x| 3.0 - 0.25 * x).collect();
    let f = fit_linear(&xs, &ys).unwrap();
    assert!(
        (f.slope + 0.25).abs() < 1e-12
            && (f.intercept - 3.0).abs() < 1e-12
            && f.rms_residual < 1e-12
    );
    // Against the closed form on noisy data: residuals orthogonal to 1 and x.
    let mut r = Rng::new(9);
    let ys: Vec<f64> = xs
        .iter()
        .map(|x| 1.0 + 0.5 * x + f64::from(r.gauss()))
        .collect();
    let f = fit_linear(&xs, &ys).unwrap();
    let res: Vec<f64> = xs.iter().zip(&ys).map(|(x, y)| y - f.at(*x)).collect();
    assert!(res.iter().sum::<f64>().abs() < 1e-9);
    assert!(res.iter().zip(&xs).map(|(r, x)| r * x).sum::<f64>().abs() < 1e-7);
    assert!((f.slope - 0.5).abs() < 0.03);
    assert!(fit_linear(&[1.0, 1.0], &[2.0, 3.0]).is_none());
    assert!(fit_linear(&[1.0, 2.0], &[2.0]).is_none());
    assert!(fit_linear(&[1.0], &[2.0]).is_none());
}

/// A one-pixel digital line (Bresenham) from a to b.
fn draw_line(img: &mut GrayImage, a: (i64, i64), b: (i64, i64)) {
    let (mut x, mut y) = a;
    let (dx, dy) = ((b.0 - a.0).abs(), -(b.1 - a.1).abs());
    let (sx, sy) = ((b.0 - a.0).signum(), (b.1 - a.1).signum());
    let mut err = dx + dy;
    loop {
        img.put_pixel(x as u32, y as u32, image::Luma([255]));
        if (x, y) == b {
            break;
        }
        let e2 = 2 * err;
        if e2 >= dy {
            err += dy;
            x += sx;
        }
        if e2 <= dx {
            err += dx;
            y += sy;
        }
    }
}

#[test]
fn segments_of_digital_lines_and_polylines() {
    let params = SegmentParams {
        min_length_px: 20.0,
        ..SegmentParams::default()
    };
    // A single line: one segment with its endpoints.
    let mut e = GrayImage::new(120, 90);
    draw_line(&mut e, (10, 80), (100, 15));
    let s = detect_segments(&e, &params).unwrap();
    assert_eq!(s.len(), 1, "{s:?}");
    assert!(
        dist(s[0].p0, [100.0, 15.0]) < 1.0 && dist(s[0].p1, [10.0, 80.0]) < 1.0,
        "{:?}",
        s[0]
    );
    assert!((s[0].length - 10f64.hypot(0.0).max((90f64).hypot(65.0))).abs() < 1.5);
    assert!(s[0].rms_px < 0.5);
    // A polyline with a corner: split at the corner into two.
    let mut e = GrayImage::new(120, 90);
    draw_line(&mut e, (10, 10), (60, 70));
    draw_line(&mut e, (60, 70), (110, 20));
    let s = detect_segments(&e, &params).unwrap();
    assert_eq!(s.len(), 2, "{s:?}");
    for seg in &s {
        assert!(dist(seg.p1, [60.0, 70.0]) < 1.5, "{seg:?}");
        assert!(
            dist(seg.p0, [10.0, 10.0]) < 1.0 || dist(seg.p0, [110.0, 20.0]) < 1.0,
            "{seg:?}"
        );
    }
    // min_length drops the short one; a gap is bridged.
    let mut e = GrayImage::new(200, 50);
    draw_line(&mut e, (5, 10), (80, 10));
    draw_line(&mut e, (83, 10), (190, 10));
    draw_line(&mut e, (20, 40), (35, 40));
    let s = detect_segments(&e, &params).unwrap();
    assert_eq!(s.len(), 1, "{s:?}");
    assert!((s[0].length - 185.0).abs() < 1e-9 && s[0].points == 184);
    assert!(s[0].direction()[0] > 0.999 && s[0].normal()[1] > 0.999);
    assert!(s[0].angle_deg().abs() < 1e-9);
    let no_join = SegmentParams {
        max_gap_px: 0.0,
        ..params.clone()
    };
    assert_eq!(detect_segments(&e, &no_join).unwrap().len(), 2);
}

#[test]
fn segments_of_a_rectangle_outline() {
    let mut img = filled(160, 120, 60);
    draw_rect(&mut img, 30, 20, 129, 99, 180);
    add_noise(&mut img, 3.0, 8);
    let edges = canny(&img, 30.0, 80.0).unwrap();
    let s = detect_segments(&edges, &SegmentParams::default()).unwrap();
    assert_eq!(s.len(), 4, "{s:?}");
    // Edges lie on the boundary between pixels 29|30, 129|130 etc.
    let corners = [[29.5, 19.5], [129.5, 19.5], [129.5, 99.5], [29.5, 99.5]];
    for seg in &s {
        let horizontal = seg.direction()[0].abs() > 0.999;
        let vertical = seg.direction()[1].abs() > 0.999;
        assert!(horizontal || vertical, "{seg:?}");
        let want = if horizontal { 100.0 } else { 80.0 };
        assert!((seg.length - want).abs() < 6.0, "{seg:?}");
        for p in [seg.p0, seg.p1] {
            let d = corners
                .iter()
                .map(|c| dist(*c, p))
                .fold(f64::INFINITY, f64::min);
            // Canny rounds the corners (σ = 1.4 blur).
            assert!(d < 3.0, "endpoint {p:?} is {d} from a corner");
        }
    }
}

#[test]
fn segments_degenerate_inputs() {
    let p = SegmentParams::default();
    assert!(detect_segments(&GrayImage::new(0, 0), &p)
        .unwrap()
        .is_empty());
    assert!(detect_segments(&filled(1, 1, 255), &p).unwrap().is_empty());
    assert!(detect_segments(&GrayImage::new(50, 50), &p)
        .unwrap()
        .is_empty());
    // A full image of edge pixels must not blow up.
    assert!(detect_segments(
        &filled(60, 40, 255),
        &SegmentParams {
            min_length_px: 0.0,
            ..p.clone()
        }
    )
    .is_ok());
    for bad in [
        SegmentParams {
            split_tolerance_px: 0.0,
            ..p.clone()
        },
        SegmentParams {
            min_length_px: f64::NAN,
            ..p.clone()
        },
        SegmentParams {
            max_gap_px: -1.0,
            ..p.clone()
        },
        SegmentParams {
            max_join_angle_deg: 200.0,
            ..p.clone()
        },
    ] {
        assert!(matches!(
            detect_segments(&GrayImage::new(5, 5), &bad),
            Err(Error::InvalidParameter(_))
        ));
    }
    // Chains cover every edge pixel exactly once.
    let img = random_image(40, 30, 3);
    let e = binarize(&img, 200, Polarity::Bright);
    let chains = trace_chains(&e);
    let total: usize = chains.iter().map(|c| c.len()).sum();
    assert_eq!(total, e.iter().filter(|&&p| p != 0).count());
    for c in &chains {
        for w in c.windows(2) {
            assert!(
                (w[0][0] as i64 - w[1][0] as i64).abs() <= 1
                    && (w[0][1] as i64 - w[1][1] as i64).abs() <= 1
            );
        }
    }
}

// ---------------------------------------------------------------------------
// Circles.

fn hough_params(rmin: f64, rmax: f64) -> HoughParams {
    HoughParams {
        min_radius_px: rmin,
        max_radius_px: rmax,
        ..HoughParams::default()
    }
}

#[test]
fn hough_finds_drawn_discs() {
    for noisy in [false, true] {
        let mut img = filled(200, 160, 170);
        let truth = [
            ([50.3, 60.6], 20.0, 60u8),
            ([140.0, 90.5], 31.4, 240),
            ([100.7, 130.2], 9.5, 90),
        ];
        for (c, r, v) in truth {
            draw_disc(&mut img, c, r, v);
        }
        if noisy {
            add_noise(&mut img, 6.0, 2);
        }
        let found = hough_circles(&img, &hough_params(6.0, 40.0)).unwrap();
        assert_eq!(found.len(), 3, "noisy {noisy}: {found:?}");
        for (c, r, _) in truth {
            let f = found
                .iter()
                .find(|f| dist(f.center, c) < 1.0)
                .unwrap_or_else(|| panic!("{c:?} not in {found:?}"));
            assert!((f.radius - r).abs() < 0.7, "radius {} for {r}", f.radius);
            assert!(f.support > 0.9 && f.inside(200, 160));
            assert!((f.visible_fraction - 1.0).abs() < 1e-9);
        }
        assert!(found.windows(2).all(|w| w[0].support >= w[1].support));
    }
}

#[test]
fn hough_circle_touching_the_border() {
    let mut img = filled(120, 100, 200);
    draw_disc(&mut img, [12.0, 50.0], 20.0, 50); // 8 px beyond the left edge
    let found = hough_circles(&img, &hough_params(10.0, 30.0)).unwrap();
    assert_eq!(found.len(), 1, "{found:?}");
    let c = &found[0];
    assert!(
        dist(c.center, [12.0, 50.0]) < 1.0 && (c.radius - 20.0).abs() < 1.0,
        "{c:?}"
    );
    assert!(!c.inside(120, 100));
    assert!(
        c.visible_fraction < 0.9 && c.visible_fraction > 0.6,
        "{c:?}"
    );
    assert!(c.visible_support() > 0.85);
    // Too little visible: refused, not guessed.
    let strict = HoughParams {
        min_visible_fraction: 0.95,
        ..hough_params(10.0, 30.0)
    };
    assert!(hough_circles(&img, &strict).unwrap().is_empty());
}

#[test]
fn hough_ring_reports_the_outer_contour() {
    // A dark rim around a lighter inside with a bright dot: a microsphere.
    let mut img = filled(100, 100, 150);
    draw_disc(&mut img, [50.0, 48.0], 18.0, 60);
    draw_disc(&mut img, [50.0, 48.0], 14.5, 140);
    draw_disc(&mut img, [50.0, 48.0], 3.0, 250);
    let outer = hough_circles(&img, &hough_params(5.0, 30.0)).unwrap();
    assert_eq!(outer.len(), 1, "{outer:?}");
    assert!(
        dist(outer[0].center, [50.0, 48.0]) < 0.5 && (outer[0].radius - 18.0).abs() < 0.7,
        "{outer:?}"
    );
}

#[test]
fn hough_degenerate_inputs() {
    let p = HoughParams::default();
    assert!(hough_circles(&GrayImage::new(0, 0), &p).unwrap().is_empty());
    assert!(hough_circles(&filled(1, 1, 3), &p).unwrap().is_empty());
    assert!(hough_circles(&filled(64, 64, 3), &p).unwrap().is_empty());
    // Straight edges only: no circle.
    let mut img = filled(100, 80, 40);
    draw_rect(&mut img, 50, 0, 99, 79, 200);
    assert!(hough_circles(&img, &p).unwrap().is_empty());
    for bad in [
        HoughParams {
            min_radius_px: 30.0,
            max_radius_px: 10.0,
            ..p.clone()
        },
        HoughParams {
            max_radius_px: f64::INFINITY,
            ..p.clone()
        },
        HoughParams {
            min_support: 2.0,
            ..p.clone()
        },
        HoughParams {
            canny_low: 90.0,
            canny_high: 10.0,
            ..p.clone()
        },
    ] {
        assert!(
            matches!(hough_circles(&img, &bad), Err(Error::InvalidParameter(_))),
            "{bad:?}"
        );
    }
    // A huge max radius is clamped to the image, not looped over.
    let mut img = filled(60, 60, 200);
    draw_disc(&mut img, [30.0, 30.0], 12.0, 40);
    let f = hough_circles(
        &img,
        &HoughParams {
            max_radius_px: 1e12,
            min_radius_px: 5.0,
            ..p
        },
    )
    .unwrap();
    assert!(
        f.iter()
            .any(|c| (c.radius - 12.0).abs() < 1.0 && dist(c.center, [30.0, 30.0]) < 1.0),
        "{f:?}"
    );
}

// ---------------------------------------------------------------------------
// The simulator's microhand scene: the lines LTPM needs, the sphere's contour.

#[test]
fn microhand_finger_lines_and_sphere() {
    use allfocus::sim::{render, Scene, SimConfig};
    for seed in 1..=5u64 {
        let cfg = SimConfig {
            seed,
            ..SimConfig::for_scene(Scene::Microhand)
        };
        let t = render(&cfg).unwrap().truth;
        let px = |um: f64| um / t.um_per_px - 0.5;
        let img = to_gray8(&t.aif);
        let edges = canny(&img, 20.0, 50.0).unwrap();
        let segs = detect_segments(&edges, &SegmentParams::default()).unwrap();
        for f in &t.fingers {
            let tip = [px(f.tip_um[0]), px(f.tip_um[1])];
            // The finger's lines start near its tip and run toward its base.
            let mut mine: Vec<&Segment> = segs
                .iter()
                .filter(|s| dist(s.p0, tip) < 40.0 && s.length > 100.0)
                .filter(|s| (s.angle_deg() - f.direction_deg).abs() < 15.0)
                .collect();
            assert!(
                mine.len() >= 4,
                "seed {seed} {}: {} lines from the tip",
                f.name,
                mine.len()
            );
            // The two border lines start at the tip and pass beside it, on
            // either side (their intersection, 9° apart, is ill-conditioned).
            mine.sort_by(|a, b| dist(a.p0, tip).total_cmp(&dist(b.p0, tip)));
            let side: Vec<f64> = mine[..2].iter().map(|s| s.signed_distance(tip)).collect();
            assert!(
                dist(mine[1].p0, tip) < 6.0,
                "seed {seed} {}: {:?}",
                f.name,
                mine[1]
            );
            assert!(
                side.iter().all(|d| d.abs() < 1.8) && side[0] * side[1] <= 0.0,
                "seed {seed} {}: {side:?}",
                f.name
            );
        }
        let hp = HoughParams {
            min_radius_px: 5.0 / 0.8,
            max_radius_px: 60.0 / 0.8,
            ..HoughParams::default()
        };
        let circles = hough_circles(&img, &hp).unwrap();
        let s = &t.spheres[0];
        let c = circles
            .first()
            .unwrap_or_else(|| panic!("seed {seed}: no circle"));
        assert!(
            dist(c.center, [px(s.center_um[0]), px(s.center_um[1])]) < 1.0,
            "seed {seed}: {c:?}"
        );
        assert!(
            (c.radius - s.radius_um / t.um_per_px).abs() < 1.0,
            "seed {seed}: {c:?} vs r {}",
            s.radius_um / t.um_per_px
        );
        assert!(c.inside(t.width, t.height) && c.support > 0.9);
    }
}

// ---------------------------------------------------------------------------
// No input panics: small and degenerate images, odd parameters.

mod fuzz {
    use super::*;
    use proptest::prelude::*;

    fn image_strategy() -> impl Strategy<Value = GrayImage> {
        (0u32..14, 0u32..14).prop_flat_map(|(w, h)| {
            proptest::collection::vec(
                prop_oneof![Just(0u8), Just(255u8), any::<u8>()],
                (w * h) as usize,
            )
            .prop_map(move |v| GrayImage::from_raw(w, h, v).unwrap())
        })
    }

    fn odd_f64() -> impl Strategy<Value = f64> {
        prop_oneof![
            Just(f64::NAN),
            Just(-1.0),
            Just(0.0),
            Just(1e300),
            0.0f64..100.0
        ]
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 200, ..ProptestConfig::default() })]
        #[test]
        fn nothing_panics(img in image_strategy(), tpl in image_strategy(), level in any::<u8>(),
                          r in 0u8..4, a in odd_f64(), b in odd_f64(), wx in 0u32..20, wy in 0u32..20) {
            let (w, h) = img.dimensions();
            let _ = otsu_level(&img);
            prop_assert_eq!(binarize(&img, level, Polarity::Dark).dimensions(), (w, h));
            prop_assert_eq!(erode(&img, r).dimensions(), (w, h));
            prop_assert_eq!(dilate(&img, r).dimensions(), (w, h));
            let c = label_components(&img, Connectivity::Four);
            prop_assert_eq!(c.labels.len(), (w * h) as usize);
            prop_assert_eq!(subtract_background(&img, &tpl, level).is_ok(), img.dimensions() == tpl.dimensions());
            if let Ok(m) = match_template_ncc(&img, &tpl, Some(Rect::new(wx, wy, 9, 9))) {
                prop_assert!(m.scores.iter().all(|s| (-1.0..=1.0).contains(s)));
                prop_assert!(best_match(&m).is_some());
            }
            let _ = match_template_ncc(&img, &tpl, None);
            let g = sobel_gradients(&img);
            prop_assert_eq!(g.gx.len(), (w * h) as usize);
            let _ = canny(&img, a as f32, b as f32);
            let sp = SegmentParams { split_tolerance_px: a, min_length_px: b, ..SegmentParams::default() };
            let _ = detect_segments(&img, &sp);
            let _ = detect_segments(&img, &SegmentParams { min_length_px: 0.0, ..SegmentParams::default() });
            let hp = HoughParams { min_radius_px: a.min(b), max_radius_px: a.max(b), min_dist_px: a, ..HoughParams::default() };
            let _ = hough_circles(&img, &hp);
            let _ = hough_circles(&img, &HoughParams { min_radius_px: 1.0, max_radius_px: 8.0, canny_low: 1.0, canny_high: 2.0, accumulator_threshold: 0.0, min_support: 0.0, min_visible_fraction: 0.0, ..HoughParams::default() });
            let pts: Vec<[f64; 2]> = img.enumerate_pixels().filter(|p| p.2[0] > 128).map(|p| [p.0 as f64, p.1 as f64]).collect();
            let _ = fit_line(&pts);
            let xs: Vec<f64> = pts.iter().map(|p| p[0]).collect();
            let ys: Vec<f64> = pts.iter().map(|p| p[1]).collect();
            let _ = fit_linear(&xs, &ys);
        }
    }
}
