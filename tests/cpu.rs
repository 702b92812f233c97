//! The CPU path against the equation: hand-computed fixtures, the naive
//! reference of paper A Eq. (1), and push-order independence.

use allfocus::focus::{
    dispersion_reference, iqm_map_reference, iqm_reference, measure_map, measure_reference,
    FocusMeasure,
};
use allfocus::stack::reference::stack_reference;
use allfocus::{Backend, Error, FocusParams, Frame, FrameView, PixelFormat, StackConfig, Stacker};
use proptest::prelude::*;

mod common;
use common::{noise_gray8, Draw, Rng};

fn gray(w: u32, h: u32, v: &[u8]) -> Frame {
    Frame::gray8(w, h, v.to_vec()).unwrap()
}

#[test]
fn dispersion_by_hand() {
    // 3×3 image, centre 9, others 1: D(centre) = 8·|9−1| = 64.
    let f = gray(3, 3, &[1, 1, 1, 1, 9, 1, 1, 1, 1]);
    assert_eq!(dispersion_reference(&f.view(), 1, 1, 1), 64);
    // Corner (0,0): clamped neighbourhood is rows {0,0,1} × cols {0,0,1}:
    // values 1,1,1 / 1,1,1 / 1,1,9 → only the (1,1) neighbour differs: 8.
    assert_eq!(dispersion_reference(&f.view(), 1, 0, 0), 8);
    // Edge (1,0): rows {0,0,1}, cols {0,1,2}: the centre-pixel neighbour (1,1) appears once: 8.
    assert_eq!(dispersion_reference(&f.view(), 1, 1, 0), 8);
}

#[test]
fn iqm_by_hand() {
    // 1×1 frame: every read clamps to the pixel itself, so D = 0 and IQM = 0.
    let f = gray(1, 1, &[200]);
    assert_eq!(iqm_reference(&f.view(), &FocusParams::default(), 0, 0), 0);
    // 2×1 frame [0, 10], r = 1, a = 0: D(0) = |0−0|·3 + |0−10|·3 (rows clamp to the same row) = 30.
    let f = gray(2, 1, &[0, 10]);
    let p = FocusParams {
        dispersion_radius: 1,
        area_radius: 0,
    };
    assert_eq!(iqm_reference(&f.view(), &p, 0, 0), 30);
    assert_eq!(iqm_reference(&f.view(), &p, 1, 0), 30);
    // a = 1 sums D over the clamped 3×3 area: 9 reads of D = 30 each.
    let p = FocusParams {
        dispersion_radius: 1,
        area_radius: 1,
    };
    assert_eq!(iqm_reference(&f.view(), &p, 0, 0), 270);
}

#[test]
fn height_without_division_is_exact() {
    use allfocus::stack::{height_by_recip, height_of, height_recip};
    // Every N up to 1024, and large ones up to the most planes a sweep has.
    let large = [1999, 4096, 4097, 30000, 32768, 65521, 65534, 65535];
    for n in (1..=1024u32).chain(large) {
        let recip = height_recip(n);
        for k in 0..n {
            assert_eq!(height_by_recip(k, recip), height_of(k, n), "k {k}, N {n}");
        }
        // Planes never reached (k ≥ N) saturate to 255.
        for k in [n, n + 1, 0xffff, 0x1_0000, u32::MAX] {
            assert_eq!(height_by_recip(k, recip), 255, "k {k}, N {n}");
        }
    }
}

#[test]
fn ties_pick_the_lowest_plane() {
    // Three identical textured planes: every pixel ties, k* = 0 everywhere.
    let tex: Vec<u8> = (0..64).map(|i| (i * 37 % 251) as u8).collect();
    let cfg = StackConfig::new(8, 8, PixelFormat::Gray8, 3);
    for order in [[0, 1, 2], [2, 1, 0], [1, 2, 0]] {
        let mut s = Stacker::new(cfg, Backend::Cpu).unwrap();
        for k in order {
            s.push(&gray(8, 8, &tex), k).unwrap();
        }
        let r = s.finish().unwrap();
        assert!(r.index.iter().all(|&k| k == 0), "order {order:?}");
    }
}

#[test]
fn sharpest_plane_wins_and_height_follows_eq1() {
    // Plane 2 of 4 carries a checkerboard, the others are flat.
    let cfg = StackConfig::new(6, 5, PixelFormat::Gray8, 4).with_swing(8.0);
    let mut s = Stacker::new(cfg, Backend::Cpu).unwrap();
    for k in 0..4 {
        let v: Vec<u8> = (0..30)
            .map(|i| {
                if k == 2 && (i % 6 + i / 6) % 2 == 0 {
                    200
                } else {
                    50
                }
            })
            .collect();
        s.push(&gray(6, 5, &v), k).unwrap();
    }
    let r = s.finish().unwrap();
    assert!(r.index.iter().all(|&k| k == 2));
    // HEIGHT = floor(256·2/4) = 128.
    assert!(r.height_map.iter().all(|&h| h == 128));
    // Neighbours are zero: the parabola gives δ = 0, depth = 2·d = 4 µm.
    assert!(r.depth_um.iter().all(|&d| (d - 4.0).abs() < 1e-6));
    // Only one plane has focus: mean = max/4, confidence = 0.75.
    assert!(r.confidence.iter().all(|&c| (c - 0.75).abs() < 1e-6));
}

fn frames_strategy() -> impl Strategy<Value = (StackConfig, Vec<Frame>)> {
    (
        // Past two 64-lane register blocks, so rows have whole and partial blocks.
        1u32..150,
        1u32..30,
        1usize..12,
        prop_oneof![
            Just(PixelFormat::Gray8),
            Just(PixelFormat::Gray16),
            Just(PixelFormat::Rgb8)
        ],
        1u32..4,
        // Windows 1..17 wide: the direct and the power-of-two area sums.
        0u32..9,
        0u8..3,
        any::<u64>(),
    )
        .prop_map(|(w, h, n, format, r, a, levels, seed)| {
            let mut rng = Rng::new(seed);
            let mut next = move || rng.next_u64();
            // `levels` 0 gives flat frames full of ties, 1 a few grey levels, 2 full range.
            let sample = |x: u64| -> u16 {
                match levels {
                    0 => 77,
                    1 => ((x % 3) * 100) as u16,
                    _ => x as u16,
                }
            };
            let cfg = StackConfig::new(w, h, format, n)
                .with_swing(n as f32 * 1.5)
                .with_focus(FocusParams {
                    dispersion_radius: r,
                    area_radius: a,
                });
            let px = (w * h) as usize;
            let frames = (0..n)
                .map(|_| {
                    match format {
                        PixelFormat::Gray8 => {
                            Frame::gray8(w, h, (0..px).map(|_| sample(next()) as u8).collect())
                        }
                        PixelFormat::Gray16 => Frame::gray16(
                            w,
                            h,
                            (0..px).map(|_| sample(next()).wrapping_mul(257)).collect(),
                        ),
                        PixelFormat::Rgb8 => {
                            Frame::rgb8(w, h, (0..3 * px).map(|_| sample(next()) as u8).collect())
                        }
                    }
                    .unwrap()
                })
                .collect();
            (cfg, frames)
        })
        .prop_filter("IQM must fit u32", |(c, _)| c.validate().is_ok())
}

fn run(cfg: StackConfig, frames: &[Frame], order: &[usize]) -> allfocus::StackResult {
    run_flushed(cfg, frames, order, 0)
}

/// Like [`run`], calling `Stacker::flush` after the i-th push where bit i of
/// `flush_mask` is set (an idle real-time worker does that).
fn run_flushed(
    cfg: StackConfig,
    frames: &[Frame],
    order: &[usize],
    flush_mask: u64,
) -> allfocus::StackResult {
    let mut s = Stacker::new(cfg, Backend::Cpu).unwrap();
    for (i, &k) in order.iter().enumerate() {
        s.push(&frames[k], k).unwrap();
        if flush_mask >> (i % 64) & 1 == 1 {
            s.flush();
        }
    }
    s.finish().unwrap()
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(160))]

    #[test]
    fn fast_cpu_equals_reference((cfg, frames) in frames_strategy(), shuffle_seed in any::<u64>()) {
        let views: Vec<FrameView> = frames.iter().map(|f| f.view()).collect();
        let want = stack_reference(&cfg, &views).unwrap();
        let n = frames.len();
        let up: Vec<usize> = (0..n).collect();
        let down: Vec<usize> = (0..n).rev().collect();
        let mut shuffled = up.clone();
        let mut rng = Rng::new(shuffle_seed);
        for i in (1..n).rev() {
            shuffled.swap(i, rng.below(i as u64 + 1) as usize);
        }
        let cases = [("up", &up, 0), ("down", &down, 0), ("shuffled", &shuffled, 0),
            ("up, flushed between pushes", &up, shuffle_seed | 1)];
        for (name, order, flush_mask) in cases {
            let got = run_flushed(cfg, &frames, order, flush_mask);
            prop_assert_eq!(&got.index, &want.index, "index, {} order", name);
            prop_assert_eq!(&got.aif, &want.aif, "aif, {} order", name);
            prop_assert_eq!(&got.height_map, &want.height_map, "height, {} order", name);
            prop_assert_eq!(&got.peak, &want.peak, "peak, {} order", name);
            prop_assert_eq!(&got.confidence, &want.confidence, "confidence, {} order", name);
            if name != "shuffled" {
                // Sequential sweeps see both neighbours of k*: the refinement matches exactly.
                prop_assert_eq!(&got.depth_um, &want.depth_um, "depth, {} order", name);
            } else {
                // Shuffled: refined where the neighbours happened to arrive next to k*,
                // else k*·d; never off by more than half a plane.
                let d = cfg.plane_um();
                for (g, k) in got.depth_um.iter().zip(&want.index) {
                    prop_assert!((g - *k as f32 * d).abs() <= 0.5 * d + 1e-4);
                }
            }
        }
    }

    #[test]
    fn iqm_of_single_plane_is_peak((cfg, frames) in frames_strategy()) {
        // With one plane, the peak map is the IQM map itself.
        let cfg = StackConfig { planes: 1, ..cfg };
        let got = run(cfg, &frames[..1], &[0]);
        prop_assert_eq!(got.peak, iqm_map_reference(&frames[0].view(), &cfg.focus));
    }
}

#[test]
fn consecutive_sweeps_reuse_state_cleanly() {
    let cfg = StackConfig::new(33, 17, PixelFormat::Gray8, 5);
    let mk = |seed: u32| -> Vec<Frame> {
        (0..5)
            .map(|k| {
                gray(
                    33,
                    17,
                    &(0..33 * 17)
                        .map(|i| ((i * (k + 3) * seed + 7) % 253) as u8)
                        .collect::<Vec<_>>(),
                )
            })
            .collect()
    };
    let (a, b) = (mk(1), mk(2));
    let mut s = Stacker::new(cfg, Backend::Cpu).unwrap();
    for (k, f) in a.iter().enumerate() {
        s.push(f, k).unwrap();
    }
    let ra = s.finish().unwrap();
    for (k, f) in b.iter().enumerate().rev() {
        s.push(f, k).unwrap();
    }
    let rb = s.finish().unwrap();
    assert_eq!(ra, run(cfg, &a, &[0, 1, 2, 3, 4]));
    assert_eq!(rb, run(cfg, &b, &[4, 3, 2, 1, 0]));
}

/// Noise frames for the batch tests: `n` planes of `w`×`h` Gray8.
fn noise(w: u32, h: u32, n: usize) -> Vec<Frame> {
    let mut rng = Rng::new(0x2545_f491_4f6c_dd1d);
    (0..n).map(|_| noise_gray8(w, h, &mut rng)).collect()
}

#[test]
fn dropping_with_a_batch_in_flight_is_fine() {
    // 8 pushes fill a batch, which goes to the pool; 11 leave one in flight
    // and three frames waiting.
    let frames = noise(70, 40, 20);
    let cfg = StackConfig::new(70, 40, PixelFormat::Gray8, 20);
    for pushes in [8, 11, 16, 20] {
        let mut s = Stacker::new(cfg, Backend::Cpu).unwrap();
        for (k, f) in frames.iter().enumerate().take(pushes) {
            s.push(f, k).unwrap();
        }
        drop(s);
    }
    // A flush starts the batch too.
    let mut s = Stacker::new(cfg, Backend::Cpu).unwrap();
    s.push(&frames[0], 0).unwrap();
    s.flush();
    drop(s);
}

#[test]
fn stacking_inside_the_pool_matches_and_does_not_hang() {
    // A caller that is itself a rayon job waits for its batches on a pool
    // thread: with one thread, the batch can only run there.
    let (n, w, h) = (27, 70, 40);
    let frames = noise(w, h, n);
    let cfg = StackConfig::new(w, h, PixelFormat::Gray8, n);
    let order: Vec<usize> = (0..n).collect();
    let want = run(cfg, &frames, &order);
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    assert_eq!(one.install(|| run(cfg, &frames, &order)), want);
    // A batch handed to the pool from this thread, finished on a pool thread.
    let mut s = Stacker::new(cfg, Backend::Cpu).unwrap();
    for (k, f) in frames.iter().enumerate() {
        s.push(f, k).unwrap();
    }
    assert_eq!(one.install(|| s.finish().unwrap()), want);
    // Several stackers at once on the pool, flushed now and then.
    use rayon::prelude::*;
    let two = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .unwrap();
    let got: Vec<_> = two.install(|| {
        (0..6u64)
            .into_par_iter()
            .map(|i| run_flushed(cfg, &frames, &order, 0x9249_2492 >> i))
            .collect()
    });
    assert!(got.iter().all(|r| *r == want));
}

#[test]
fn bad_inputs_are_typed_errors() {
    let cfg = StackConfig::new(4, 4, PixelFormat::Gray8, 2);
    let mut s = Stacker::new(cfg, Backend::Cpu).unwrap();
    assert!(matches!(s.finish(), Err(Error::EmptyStack)));
    assert!(matches!(
        s.push(&gray(3, 4, &[0; 12]), 0),
        Err(Error::SizeMismatch { .. })
    ));
    let rgb = Frame::rgb8(4, 4, vec![0; 48]).unwrap();
    assert!(matches!(s.push(&rgb, 0), Err(Error::FormatMismatch { .. })));
    assert!(matches!(
        s.push(&gray(4, 4, &[0; 16]), 2),
        Err(Error::PlaneOutOfRange { .. })
    ));
    s.push(&gray(4, 4, &[0; 16]), 1).unwrap();
    assert!(matches!(
        s.push(&gray(4, 4, &[0; 16]), 1),
        Err(Error::DuplicatePlane(1))
    ));
    assert!(matches!(
        Frame::gray8(0, 4, vec![]),
        Err(Error::ZeroSize { .. })
    ));
    assert!(matches!(
        Frame::gray8(2, 2, vec![0; 3]),
        Err(Error::BufferLength { .. })
    ));
    let bad = |c: StackConfig| Stacker::new(c, Backend::Cpu).err();
    assert!(matches!(
        bad(StackConfig { planes: 0, ..cfg }),
        Some(Error::EmptyStack)
    ));
    assert!(matches!(
        bad(cfg.with_swing(0.0)),
        Some(Error::InvalidParameter(_))
    ));
    assert!(matches!(
        bad(cfg.with_swing(f32::NAN)),
        Some(Error::InvalidParameter(_))
    ));
    let focus = |r, a| {
        cfg.with_focus(FocusParams {
            dispersion_radius: r,
            area_radius: a,
        })
    };
    assert!(matches!(bad(focus(0, 2)), Some(Error::InvalidParameter(_))));
    assert!(matches!(
        bad(focus(1, 99)),
        Some(Error::InvalidParameter(_))
    ));
    // 16-bit with the largest radii overflows 32-bit IQM: refused, not wrapped.
    let wide = StackConfig::new(4, 4, PixelFormat::Gray16, 2).with_focus(FocusParams {
        dispersion_radius: 8,
        area_radius: 16,
    });
    assert!(matches!(bad(wide), Some(Error::InvalidParameter(_))));
}

#[test]
fn other_measures_by_hand() {
    // 3×3, centre 9 on 1: the modified Laplacian at the centre is 2·|18 − 2| = 32.
    let f = gray(3, 3, &[1, 1, 1, 1, 9, 1, 1, 1, 1]);
    let p0 = FocusParams {
        dispersion_radius: 1,
        area_radius: 0,
    };
    assert_eq!(
        measure_reference(&f.view(), FocusMeasure::Mlap, &p0, 1, 1),
        32
    );
    // Sobel of a symmetric peak is zero at the peak…
    assert_eq!(
        measure_reference(&f.view(), FocusMeasure::Tenengrad, &p0, 1, 1),
        0
    );
    // …and at (0,1) (clamped left column) Gx = 2·(9−1) = 16, Gy = 0: 256.
    assert_eq!(
        measure_reference(&f.view(), FocusMeasure::Tenengrad, &p0, 0, 1),
        256
    );
    // Variance over the whole 3×3 (a = 1 at the centre): n·ΣI² − (ΣI)² = 9·89 − 17² = 512.
    let p1 = FocusParams {
        dispersion_radius: 1,
        area_radius: 1,
    };
    assert_eq!(
        measure_reference(&f.view(), FocusMeasure::Variance, &p1, 1, 1),
        512
    );
    // A flat frame has no focus under any measure.
    let flat = gray(4, 3, &[50; 12]);
    for m in FocusMeasure::ALL {
        assert_eq!(measure_reference(&flat.view(), m, &p1, 2, 1), 0, "{m:?}");
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    #[test]
    fn measure_maps_equal_the_definitions((cfg, frames) in frames_strategy(), m in 0usize..4) {
        let measure = FocusMeasure::ALL[m];
        prop_assume!(measure.validate(&cfg.focus, cfg.format).is_ok());
        let f = frames[0].view();
        let mut map = Vec::new();
        measure_map(&f, measure, &cfg.focus, &mut map);
        for y in 0..cfg.height {
            for x in 0..cfg.width {
                let want = measure_reference(&f, measure, &cfg.focus, x, y);
                prop_assert_eq!(map[(y * cfg.width + x) as usize], want, "{:?} at ({}, {})", measure, x, y);
            }
        }
    }

    #[test]
    fn every_measure_stacks_like_the_reference((cfg, frames) in frames_strategy(), m in 1usize..4) {
        let cfg = cfg.with_measure(FocusMeasure::ALL[m]);
        prop_assume!(cfg.validate().is_ok());
        let views: Vec<FrameView> = frames.iter().map(|f| f.view()).collect();
        let want = stack_reference(&cfg, &views).unwrap();
        let got = run(cfg, &frames, &(0..frames.len()).collect::<Vec<_>>());
        prop_assert_eq!(&got.index, &want.index);
        prop_assert_eq!(&got.aif, &want.aif);
        prop_assert_eq!(&got.peak, &want.peak);
        prop_assert_eq!(&got.depth_um, &want.depth_um);
    }
}

#[test]
fn measures_that_overflow_are_refused() {
    let c = StackConfig::new(8, 8, PixelFormat::Gray16, 3).with_measure(FocusMeasure::Tenengrad);
    assert!(matches!(
        Stacker::new(c, Backend::Cpu).err(),
        Some(Error::InvalidParameter(_))
    ));
    let c = StackConfig::new(8, 8, PixelFormat::Gray8, 3)
        .with_measure(FocusMeasure::Variance)
        .with_focus(FocusParams {
            dispersion_radius: 1,
            area_radius: 9,
        });
    assert!(matches!(
        Stacker::new(c, Backend::Cpu).err(),
        Some(Error::InvalidParameter(_))
    ));
    assert!("laplace".parse::<FocusMeasure>().is_err());
    assert_eq!("MLAP".parse::<FocusMeasure>().unwrap(), FocusMeasure::Mlap);
}

/// The 8-bit grey engines on every compiled path (the variable caps the one
/// picked at run time; another test running meanwhile merely gets another
/// correct path): the hand-written AVX-512 kernels serve r = 1 (D) and every
/// r (the selection) on u16 lanes (a ≤ 2) and u32 lanes (a ≥ 3), and the
/// proptests above draw those cases only now and then.
#[test]
fn gray8_every_simd_level_equals_reference() {
    let mut rng = Rng::new(0x9e37_79b9_7f4a_7c15);
    let mut next = move || rng.next_u64();
    for (w, h) in [(1, 1), (63, 17), (65, 3), (130, 40)] {
        for r in [1, 2] {
            for a in [0, 1, 2, 3, 7, 15, 16] {
                let n = 10;
                let cfg = StackConfig::new(w, h, PixelFormat::Gray8, n)
                    .with_swing(15.0)
                    .with_focus(FocusParams {
                        dispersion_radius: r,
                        area_radius: a,
                    });
                let frames: Vec<Frame> = (0..n)
                    .map(|k| {
                        // Half the frames with a few grey levels, for ties.
                        let v = (0..w * h)
                            .map(|_| {
                                if k % 2 == 0 {
                                    next() as u8
                                } else {
                                    (next() % 3 * 90) as u8
                                }
                            })
                            .collect();
                        Frame::gray8(w, h, v).unwrap()
                    })
                    .collect();
                let views: Vec<FrameView> = frames.iter().map(|f| f.view()).collect();
                let want = stack_reference(&cfg, &views).unwrap();
                let up: Vec<usize> = (0..n).collect();
                let down: Vec<usize> = (0..n).rev().collect();
                for level in ["baseline", "avx2", "avx512"] {
                    for order in [&up, &down] {
                        std::env::set_var("ALLFOCUS_SIMD", level);
                        let got = run(cfg, &frames, order);
                        std::env::remove_var("ALLFOCUS_SIMD");
                        let what =
                            format!("{w}x{h}, r {r}, a {a}, {level}, first plane {}", order[0]);
                        assert_eq!(got.index, want.index, "index, {what}");
                        assert_eq!(got.aif, want.aif, "aif, {what}");
                        assert_eq!(got.height_map, want.height_map, "height, {what}");
                        assert_eq!(got.peak, want.peak, "peak, {what}");
                        assert_eq!(got.depth_um, want.depth_um, "depth, {what}");
                        assert_eq!(got.confidence, want.confidence, "confidence, {what}");
                    }
                }
            }
        }
    }
}
