//! Localisation (paper A §III.D, §IV.A, §V.A; paper B §3): hand-made cases
//! with known answers, then simulated scenes against their ground truth.

use allfocus::focus::{iqm_reference, FocusParams};
use allfocus::locate::ltpm::{self, match_pattern, FingerLine, LtpmParams, PatternMatch};
use allfocus::locate::silhouette::{self, SilhouetteParams};
use allfocus::locate::spheres::{self, SphereParams};
use allfocus::locate::template::{self, TemplateParams, TipTemplate};
use allfocus::locate::track::{TrackParams, Tracker};
use allfocus::locate::zfocus::{curve_peak, focus_curve, partial_iqm};
use allfocus::locate::Geometry;
use allfocus::sim::{self, Scene, SimConfig, SimStack};
use allfocus::{Backend, Error, Frame, StackResult};

mod common;
use common::{noise_gray8, Rng};

fn noise_frame(w: u32, h: u32, seed: u64) -> Frame {
    noise_gray8(w, h, &mut Rng::new(seed))
}

#[test]
fn partial_iqm_is_the_sum_of_eq1_over_the_window() {
    let f = noise_frame(23, 17, 3);
    for params in [FocusParams::PAPER, FocusParams::default()] {
        for (c, half) in [
            ([11.0f64, 8.0f64], 3u32),
            ([0.0, 0.0], 4),
            ([22.0, 16.0], 2),
            ([5.4, 15.6], 6),
        ] {
            let (cx, cy) = (f64::round(c[0]) as i64, f64::round(c[1]) as i64);
            let h = half as i64;
            let mut want = 0u64;
            for y in (cy - h).max(0)..=(cy + h).min(16) {
                for x in (cx - h).max(0)..=(cx + h).min(22) {
                    want += iqm_reference(&f.view(), &params, x as u32, y as u32) as u64;
                }
            }
            assert_eq!(partial_iqm(&f, c, half, &params), want, "{c:?} {half}");
        }
    }
}

#[test]
fn focus_curve_peak_recovers_a_gaussian_exactly() {
    // A Gaussian focus curve: the 3-point Gaussian fit is exact on it.
    for true_peak in [7.0, 7.3, 12.45, 20.9] {
        let totals: Vec<u64> = (0..30)
            .map(|k| {
                let d = k as f64 - true_peak;
                (1e6 * (-d * d / 8.0).exp()).round() as u64 + 1
            })
            .collect();
        let c = curve_peak(totals, 2.0);
        assert!(
            (c.peak - true_peak).abs() < 0.01,
            "{} vs {true_peak}",
            c.peak
        );
        assert!((c.z_um - 2.0 * true_peak).abs() < 0.02);
        assert!(c.confidence > 0.5);
    }
    // Ends are not refined; a flat curve has no confidence.
    let c = curve_peak(vec![9, 5, 1], 1.0);
    assert_eq!((c.peak_plane, c.peak), (0, 0.0));
    assert_eq!(curve_peak(vec![4; 10], 1.0).confidence, 0.0);
}

#[test]
fn focus_curve_rejects_bad_stacks() {
    let g = Geometry {
        um_per_px: 1.0,
        swing_um: 10.0,
        planes: 10,
    };
    let p = FocusParams::PAPER;
    assert!(matches!(
        focus_curve(&[], [1.0, 1.0], 2, &p, &g),
        Err(Error::EmptyStack)
    ));
    let frames = [noise_frame(8, 8, 1), noise_frame(9, 8, 2)];
    assert!(matches!(
        focus_curve(&frames, [1.0, 1.0], 2, &p, &g),
        Err(Error::SizeMismatch { .. })
    ));
    let frames = [noise_frame(8, 8, 1)];
    assert!(focus_curve(&frames, [f64::NAN, 1.0], 2, &p, &g).is_err());
}

fn pm(start: usize, count: usize, missed: Option<u8>) -> Option<PatternMatch> {
    Some(PatternMatch {
        start,
        count,
        missed,
    })
}

#[test]
fn ltpm_tables_1_and_2() {
    let len = |n: usize| vec![50.0; n];
    // Table 1 and each row of Table 2.
    assert_eq!(match_pattern(&[0, 1, 0, 1], &len(4)), pm(0, 4, None));
    assert_eq!(match_pattern(&[1, 0, 1], &len(3)), pm(0, 3, Some(1)));
    assert_eq!(match_pattern(&[0, 0, 1], &len(3)), pm(0, 3, Some(2)));
    assert_eq!(match_pattern(&[0, 1, 1], &len(3)), pm(0, 3, Some(3)));
    assert_eq!(match_pattern(&[0, 1, 0], &len(3)), pm(0, 3, Some(4)));
    // Extra lines (a ghost, a broken border): a neighbouring window matches.
    assert_eq!(match_pattern(&[1, 0, 1, 0, 1], &len(5)), pm(1, 4, None));
    assert_eq!(match_pattern(&[0, 0, 1, 0, 1], &len(5)), pm(1, 4, None));
    // Of two matching windows the longer lines win.
    assert_eq!(
        match_pattern(&[0, 1, 0, 1, 0, 1], &[9.0, 9.0, 9.0, 9.0, 90.0, 90.0]),
        pm(2, 4, None)
    );
    // Rejected: too few lines, and patterns no table row explains.
    for bad in [
        &[][..],
        &[0],
        &[0, 1],
        &[0, 0, 0],
        &[1, 1, 1],
        &[1, 0, 0],
        &[1, 1, 0],
        &[1, 1, 0, 0],
        &[1, 0, 0, 0],
        &[0, 0, 0, 0],
    ] {
        assert_eq!(match_pattern(bad, &len(bad.len())), None, "{bad:?}");
    }
}

#[test]
fn ltpm_inner_lines_follow_the_missed_line() {
    let inner = |m: Option<PatternMatch>| m.unwrap().inner();
    assert_eq!(inner(pm(0, 4, None)), vec![1, 2]);
    assert_eq!(inner(pm(2, 4, None)), vec![3, 4]);
    assert_eq!(inner(pm(0, 3, Some(1))), vec![0, 1]);
    assert_eq!(inner(pm(0, 3, Some(2))), vec![1]);
    assert_eq!(inner(pm(0, 3, Some(3))), vec![1]);
    assert_eq!(inner(pm(1, 3, Some(4))), vec![2, 3]);
}

#[test]
fn ltpm_groups_by_the_mean_lower_end_point() {
    let l = |x: f64| FingerLine::new([x, 10.0], [x - 5.0, 200.0], 0);
    let lines = [l(100.0), l(110.0), l(300.0), l(120.0), l(310.0)];
    let (left, right) = ltpm::group_lines(&lines);
    assert_eq!(left.len(), 3);
    assert_eq!(right.len(), 2);
    assert!(ltpm::group_lines(&[]).0.is_empty());
}

/// A hand-drawn finger, tip up at `tip` (px), leaning `lean` px per px of
/// height, half width growing `taper` px per px: grey background 140, dark
/// borders 60, bright middle 200 (|u| < 0.4 of the half width, where that is
/// over 2 px; the last pixels of the tip are all dark, as partial coverage
/// makes them in a real image). HEIGHT rises
/// along the finger by `dh` levels per px of height from `h0` at the tip.
struct Finger {
    tip: [f64; 2],
    lean: f64,
    taper: f64,
    h0: f64,
    dh: f64,
}

fn draw_finger(img: &mut [u8], height: &mut [u8], w: usize, f: Finger) {
    let Finger {
        tip,
        lean,
        taper,
        h0,
        dh,
    } = f;
    let h = img.len() / w;
    for y in 0..h {
        let s = y as f64 + 0.5 - tip[1];
        if s < 0.0 {
            continue;
        }
        let cx = tip[0] + lean * s;
        let half = (taper * s).max(1.0);
        for x in 0..w {
            let u = (x as f64 + 0.5 - cx).abs();
            if u <= half {
                img[y * w + x] = if u < 0.4 * half && half > 2.0 {
                    200
                } else {
                    60
                };
                height[y * w + x] = (h0 + dh * s).round().clamp(0.0, 255.0) as u8;
            }
        }
    }
}

fn fake_result(img: Vec<u8>, height: Vec<u8>, w: u32, swing: f32) -> StackResult {
    let n = img.len();
    let h = n as u32 / w;
    StackResult {
        width: w,
        height: h,
        planes: 60,
        swing_um: swing,
        planes_pushed: 60,
        aif: Frame::gray8(w, h, img).unwrap(),
        index: vec![0; n],
        depth_um: height.iter().map(|&v| v as f32 * swing / 256.0).collect(),
        height_map: height,
        peak: vec![0; n],
        confidence: vec![0.0; n],
        depth_regularized_um: Vec::new(),
        trusted: Vec::new(),
    }
}

#[test]
fn ltpm_finds_hand_drawn_fingers() {
    let (w, h) = (320usize, 320usize);
    let mut img = vec![140u8; w * h];
    let mut height = vec![0u8; w * h];
    draw_finger(
        &mut img,
        &mut height,
        w,
        Finger {
            tip: [120.0, 80.0],
            lean: -0.15,
            taper: 0.12,
            h0: 100.0,
            dh: 0.5,
        },
    );
    draw_finger(
        &mut img,
        &mut height,
        w,
        Finger {
            tip: [180.0, 90.0],
            lean: 0.15,
            taper: 0.12,
            h0: 110.0,
            dh: 0.5,
        },
    );
    let geom = Geometry {
        um_per_px: 1.0,
        swing_um: 80.0,
        planes: 60,
    };
    let r = fake_result(img, height, w as u32, 80.0);
    let report = ltpm::analyse(&r, &geom, &LtpmParams::default()).unwrap();
    assert_eq!(report.fingers.len(), 2, "{:?}", report.fingers);
    for (f, tip, h0) in [
        (&report.fingers[0], [120.0, 80.0], 100.0),
        (&report.fingers[1], [180.0, 90.0], 110.0),
    ] {
        assert_eq!(f.pattern, "0101", "{}", f.tip.name);
        let e = (f.tip.tip_px[0] + 0.5 - tip[0]).hypot(f.tip.tip_px[1] + 0.5 - tip[1]);
        assert!(e <= 1.5, "{} tip {:?} vs {tip:?}", f.tip.name, f.tip.tip_px);
        // z = H·SWING/256 at the tip; dz/ds = 0.5·80/256 µm per px along y.
        let z_tip = h0 * 80.0 / 256.0;
        assert!(
            (f.tip.tip_um[2] - z_tip).abs() < 1.0,
            "{} z {}",
            f.tip.name,
            f.tip.tip_um[2]
        );
        let incl = f.tip.inclination_deg.unwrap();
        let want = (0.5f64 * 80.0 / 256.0 / (1.0 + 0.15f64 * 0.15).sqrt())
            .atan()
            .to_degrees();
        assert!((incl - want).abs() < 2.0, "inclination {incl} vs {want}");
    }
    assert_eq!(report.fingers[0].tip.name, "left");
    assert_eq!(report.fingers[1].tip.name, "right");
}

#[test]
fn degenerate_images_are_not_found() {
    let geom = Geometry {
        um_per_px: 0.8,
        swing_um: 80.0,
        planes: 60,
    };
    let (w, h) = (128u32, 96u32);
    let flat = fake_result(
        vec![128; (w * h) as usize],
        vec![0; (w * h) as usize],
        w,
        80.0,
    );
    assert!(matches!(
        ltpm::locate_fingers(&flat, &geom, &LtpmParams::default()),
        Err(Error::NotFound(_))
    ));
    assert!(matches!(
        spheres::locate_spheres(&flat, &geom, &SphereParams::default()),
        Err(Error::NotFound(_))
    ));
    let frames = vec![flat.aif.clone(); 4];
    assert!(matches!(
        silhouette::locate_needles(&flat.aif, &frames, &geom, &SilhouetteParams::default()),
        Err(Error::NotFound(_))
    ));
    // A 1×1 image.
    let one = fake_result(vec![9], vec![0], 1, 80.0);
    assert!(ltpm::locate_fingers(&one, &geom, &LtpmParams::default()).is_err());
    assert!(spheres::locate_spheres(&one, &geom, &SphereParams::default()).is_err());
    // Bad geometry is a parameter error, not a panic.
    let bad = Geometry {
        um_per_px: 0.0,
        ..geom
    };
    assert!(matches!(
        ltpm::locate_fingers(&flat, &bad, &LtpmParams::default()),
        Err(Error::InvalidParameter(_))
    ));
}

#[test]
fn one_finger_in_view_gives_one_tip() {
    let (w, h) = (256usize, 256usize);
    let mut img = vec![140u8; w * h];
    let mut height = vec![0u8; w * h];
    draw_finger(
        &mut img,
        &mut height,
        w,
        Finger {
            tip: [128.0, 60.0],
            lean: 0.05,
            taper: 0.12,
            h0: 100.0,
            dh: 0.5,
        },
    );
    let geom = Geometry {
        um_per_px: 1.0,
        swing_um: 80.0,
        planes: 60,
    };
    let r = fake_result(img, height, w as u32, 80.0);
    // One finger's four lines split by their mean into two groups of two:
    // neither matches a table, so nothing is a wrong guess.
    match ltpm::locate_fingers(&r, &geom, &LtpmParams::default()) {
        Err(Error::NotFound(_)) => {}
        Ok(tips) => assert!(tips.len() <= 1, "{tips:?}"),
        Err(e) => panic!("{e}"),
    }
}

#[test]
fn a_circle_cut_by_the_border_is_not_reported() {
    let (w, h) = (200usize, 160usize);
    let mut img = vec![140u8; w * h];
    // A ring (dark rim, bright centre) centred 10 px outside the left edge.
    for y in 0..h {
        for x in 0..w {
            let d = (x as f64 + 10.0).hypot(y as f64 - 80.0);
            if d < 40.0 {
                img[y * w + x] = if d < 30.0 { 150 } else { 50 };
            }
        }
    }
    let geom = Geometry {
        um_per_px: 1.0,
        swing_um: 80.0,
        planes: 60,
    };
    let r = fake_result(img, vec![100; w * h], w as u32, 80.0);
    match spheres::locate_spheres(&r, &geom, &SphereParams::default()) {
        Err(Error::NotFound(_)) => {}
        Ok(s) => panic!("a cut circle was reported: {s:?}"),
        Err(e) => panic!("{e}"),
    }
}

// ---- Simulated scenes against ground truth -------------------------------

fn render(cfg: &SimConfig) -> (SimStack, StackResult, Geometry) {
    let stack = sim::render(cfg).unwrap();
    let result = stack.run_stacker(Backend::Cpu).unwrap();
    let geom = stack.truth.geometry();
    (stack, result, geom)
}

#[test]
fn ltpm_tips_on_simulated_hands() {
    let mut z_sq = Vec::new();
    for seed in 1..=4 {
        let cfg = SimConfig {
            seed,
            ..SimConfig::for_scene(Scene::Microhand)
        };
        let (stack, result, geom) = render(&cfg);
        let tips = ltpm::locate_fingers(&result, &geom, &LtpmParams::default()).unwrap();
        assert_eq!(tips.len(), 2, "seed {seed}: {tips:?}");
        for t in &tips {
            let truth = stack
                .truth
                .fingers
                .iter()
                .find(|f| f.name == t.name)
                .unwrap();
            let dxy = (t.tip_um[0] - truth.tip_um[0]).hypot(t.tip_um[1] - truth.tip_um[1]);
            assert!(
                dxy <= 1.0 * geom.um_per_px * 1.5,
                "seed {seed} {}: xy error {dxy:.2} µm",
                t.name
            );
            z_sq.push((t.tip_um[2] - truth.tip_um[2]).powi(2));
            let di = (t.inclination_deg.unwrap() - truth.inclination_deg).abs();
            assert!(
                di < 3.0,
                "seed {seed} {}: inclination off by {di:.1}°",
                t.name
            );
        }
    }
    let z_rms = (z_sq.iter().sum::<f64>() / z_sq.len() as f64).sqrt();
    assert!(z_rms <= 1.0, "z RMS {z_rms:.2} µm");
}

#[test]
fn sphere_centres_on_simulated_scenes() {
    for d in [20.0, 55.0, 96.0] {
        let cfg = SimConfig {
            seed: 2,
            sphere_diameter_um: Some(d),
            ..SimConfig::for_scene(Scene::Microhand)
        };
        let (stack, result, geom) = render(&cfg);
        let found = spheres::locate_spheres(&result, &geom, &SphereParams::default()).unwrap();
        let truth = &stack.truth.spheres[0];
        let s = found
            .iter()
            .min_by(|a, b| {
                let da = (a.center_um[0] - truth.center_um[0])
                    .hypot(a.center_um[1] - truth.center_um[1]);
                let db = (b.center_um[0] - truth.center_um[0])
                    .hypot(b.center_um[1] - truth.center_um[1]);
                da.total_cmp(&db)
            })
            .unwrap();
        let dxy = (s.center_um[0] - truth.center_um[0]).hypot(s.center_um[1] - truth.center_um[1]);
        assert!(dxy < 2.0, "{d} µm: centre xy off by {dxy:.2} µm");
        assert!(
            (s.radius_um - truth.radius_um).abs() < 2.0,
            "{d} µm: radius {:.1} vs {:.1}",
            s.radius_um,
            truth.radius_um
        );
        let dz = s.center_um[2] - truth.center_um[2];
        assert!(dz.abs() <= 0.5, "{d} µm: centre z off by {dz:.2} µm");
    }
}

#[test]
fn silhouette_and_template_tips_on_the_needles_scene() {
    let cfg = SimConfig {
        seed: 3,
        ..SimConfig::for_scene(Scene::Needles)
    };
    let (stack, result, geom) = render(&cfg);
    let frames = stack.frames_in_plane_order();
    let tips =
        silhouette::locate_needles(&result.aif, &frames, &geom, &SilhouetteParams::default())
            .unwrap();
    assert_eq!(tips[0].name, "upper");
    assert_eq!(tips[1].name, "lower");
    let tp = TemplateParams::default();
    for t in &tips {
        let truth = stack
            .truth
            .fingers
            .iter()
            .find(|f| f.name == t.name)
            .unwrap();
        let dxy = (t.tip_um[0] - truth.tip_um[0]).hypot(t.tip_um[1] - truth.tip_um[1]);
        assert!(
            dxy <= 1.5 * geom.um_per_px,
            "{}: xy error {dxy:.2} µm",
            t.name
        );
        let dz = t.tip_um[2] - truth.tip_um[2];
        assert!(dz.abs() <= 1.5, "{}: z error {dz:.2} µm", t.name);
        let tpl = TipTemplate::capture(&t.name, &result.aif, t.tip_px, &tp).unwrap();
        let m = template::locate_with_template(&tpl, &result.aif, &frames, &geom, &tp).unwrap();
        let dxy = (m.tip_um[0] - truth.tip_um[0]).hypot(m.tip_um[1] - truth.tip_um[1]);
        assert!(
            dxy <= 1.5 * geom.um_per_px,
            "template {}: xy error {dxy:.2} µm",
            t.name
        );
        assert!((m.tip_um[2] - truth.tip_um[2]).abs() <= 1.5);
    }
}

#[test]
fn background_subtraction_isolates_the_moving_needle() {
    let cfg = SimConfig {
        seed: 4,
        ..SimConfig::for_scene(Scene::Needles)
    };
    let before = sim::render(&cfg).unwrap();
    let bg = before.run_stacker(Backend::Cpu).unwrap();
    let mut model = sim::layout(&cfg);
    let mut moved = None;
    for o in &mut model.objects {
        if let sim::scene::Object::Glass(g) = o {
            if g.name == "upper" {
                g.tip_um[0] -= 25.0;
                g.tip_um[1] += 12.0;
                moved = Some(g.tip_um);
            }
        }
    }
    let after = sim::render_model(&cfg, &model).unwrap();
    let now = after.run_stacker(Backend::Cpu).unwrap();
    let geom = after.truth.geometry();
    let tip = silhouette::locate_moving_needle(
        &now.aif,
        &bg.aif,
        &after.frames_in_plane_order(),
        &geom,
        &SilhouetteParams::default(),
    )
    .unwrap();
    let want = moved.unwrap();
    let dxy = (tip.tip_um[0] - want[0]).hypot(tip.tip_um[1] - want[1]);
    assert!(dxy <= 1.5 * geom.um_per_px, "moving tip off by {dxy:.2} µm");
}

#[test]
fn tracker_follows_a_moving_hand() {
    let cfg = SimConfig {
        seed: 5,
        width: 384,
        height: 384,
        ..SimConfig::for_scene(Scene::Microhand)
    };
    let base = sim::layout(&cfg);
    let geom = Geometry {
        um_per_px: cfg.optics.um_per_px(),
        swing_um: cfg.swing_um,
        planes: cfg.planes(),
    };
    let mut tracker = Tracker::new(TrackParams::default());
    let mut windows = 0;
    for i in 0..6 {
        let mut model = base.clone();
        for o in &mut model.objects {
            if let sim::scene::Object::Glass(g) = o {
                g.tip_um[0] += 6.0 * i as f64;
                g.velocity_um_s = [90.0, 0.0, 0.0];
            }
        }
        let stack = sim::render_model(&cfg, &model).unwrap();
        let result = stack.run_stacker(Backend::Cpu).unwrap();
        let step = tracker.step(&result, &geom);
        assert!(step.found, "sweep {i}: {:?}", step.error);
        windows += step.window.is_some() as usize;
        for t in &step.tips {
            let truth = stack
                .truth
                .fingers
                .iter()
                .find(|f| f.name == t.name)
                .unwrap();
            let dxy = (t.tip_um[0] - truth.tip_um[0]).hypot(t.tip_um[1] - truth.tip_um[1]);
            assert!(dxy <= 3.0, "sweep {i} {}: {dxy:.2} µm", t.name);
        }
    }
    // After the first sweep every search used the predicted window.
    assert_eq!(windows, 5);
}
