//! The synthetic microscope: determinism, physics sanity, truth files, and a
//! regression guard on the CPU stacker's accuracy against the ground truth.

use allfocus::eval::evaluate;
use allfocus::focus::{iqm_map_reference, FocusParams};
use allfocus::sim::{self, Direction, Scene, SimConfig, Truth};
use allfocus::{Backend, Frame, Pixels};

fn small(scene: Scene, seed: u64) -> SimConfig {
    SimConfig {
        scene,
        seed,
        width: 128,
        height: 128,
        swing_um: 40.0,
        frame: 1,
        ..SimConfig::default()
    }
}

fn gray8(f: &Frame) -> &[u8] {
    match f.pixels() {
        Pixels::Gray8(v) => v,
        _ => panic!("expected Gray8"),
    }
}

#[test]
fn same_seed_same_frames_other_seed_other_frames() {
    let cfg = small(Scene::Microhand, 5);
    let a = sim::render(&cfg).unwrap();
    let b = sim::render(&cfg).unwrap();
    assert_eq!(a.frames, b.frames);
    assert_eq!(a.truth.aif, b.truth.aif);
    assert_eq!(a.truth.to_json(), b.truth.to_json());
    let c = sim::render(&SimConfig { seed: 6, ..cfg }).unwrap();
    assert_ne!(a.frames, c.frames);
    assert_ne!(a.truth.fingers, c.truth.fingers);
}

#[test]
fn frames_do_not_depend_on_the_thread_count() {
    let cfg = SimConfig {
        pipette: true,
        ..small(Scene::Microhand, 12)
    };
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let one = pool.install(|| sim::render(&cfg)).unwrap();
    let many = sim::render(&cfg).unwrap();
    assert_eq!(one.frames, many.frames);
    assert_eq!(one.truth.aif, many.truth.aif);
}

#[test]
fn every_scene_and_bit_depth_renders() {
    for scene in Scene::ALL {
        for bits in [8u8, 12, 16] {
            let cfg = SimConfig {
                bit_depth: bits,
                width: 96,
                height: 80,
                pipette: scene == Scene::Spheres,
                ..small(scene, 3)
            };
            let s = sim::render(&cfg).unwrap();
            assert_eq!(s.frames.len(), 30);
            let max = s
                .frames
                .iter()
                .map(|f| match f.pixels() {
                    Pixels::Gray8(v) => *v.iter().max().unwrap() as u32,
                    Pixels::Gray16(v) => *v.iter().max().unwrap() as u32,
                    Pixels::Rgb8(_) => unreachable!(),
                })
                .max()
                .unwrap();
            assert!(max < (1 << bits), "{scene:?} {bits}-bit: {max}");
            assert!(
                max > (1 << bits) / 4,
                "{scene:?} {bits}-bit: too dark ({max})"
            );
            assert_eq!(s.frames[0].format(), cfg.format());
        }
    }
}

#[test]
fn tiny_and_odd_sizes_render() {
    for (w, h) in [(8, 8), (9, 13), (301, 17), (33, 65)] {
        for scene in Scene::ALL {
            let cfg = SimConfig {
                width: w,
                height: h,
                pipette: true,
                motion: sim::Motion {
                    glass_um_s: [50.0, -20.0, 10.0],
                    spheres_um_s: [0.0, 30.0, 0.0],
                },
                ..small(scene, 1)
            };
            let s = sim::render(&cfg).unwrap();
            assert_eq!(s.frames[0].width(), w);
            assert_eq!(s.truth.depth_um.len(), (w * h) as usize);
            let r = s.run_stacker(Backend::Cpu).unwrap();
            evaluate(&s.truth, &r).unwrap();
        }
    }
}

#[test]
fn bad_configs_are_errors() {
    let base = small(Scene::Surface, 1);
    for cfg in [
        SimConfig {
            width: 0,
            ..base.clone()
        },
        SimConfig {
            frame: 0,
            ..base.clone()
        },
        SimConfig {
            swing_um: -1.0,
            ..base.clone()
        },
        SimConfig {
            swing_um: f64::NAN,
            ..base.clone()
        },
        SimConfig {
            bit_depth: 10,
            ..base.clone()
        },
        SimConfig {
            vibration_um: f64::INFINITY,
            ..base.clone()
        },
        SimConfig {
            slice_um: Some(0.0),
            ..base.clone()
        },
        SimConfig {
            fps: 0.0,
            ..base.clone()
        },
    ] {
        assert!(
            matches!(sim::render(&cfg), Err(allfocus::Error::InvalidParameter(_))),
            "{cfg:?}"
        );
    }
    let mut bad_optics = base.clone();
    bad_optics.optics.na = 1.2;
    assert!(sim::render(&bad_optics).is_err());
}

#[test]
fn down_sweep_reverses_the_planes() {
    let up = sim::render(&SimConfig {
        noise: false,
        ..small(Scene::Surface, 9)
    })
    .unwrap();
    let down = sim::render(&SimConfig {
        noise: false,
        direction: Direction::Down,
        ..small(Scene::Surface, 9)
    })
    .unwrap();
    let n = up.frames.len();
    assert_eq!(down.truth.plane_index, (0..n).rev().collect::<Vec<_>>());
    for i in 0..n {
        assert_eq!(up.frames[i], down.frames[n - 1 - i]);
    }
    // The stacker gives the same answer either way.
    let (a, b) = (
        up.run_stacker(Backend::Cpu).unwrap(),
        down.run_stacker(Backend::Cpu).unwrap(),
    );
    assert_eq!(a.index, b.index);
}

/// Local variance over a (2r+1)² window at (x, y).
fn local_variance(f: &Frame, x: usize, y: usize, r: usize) -> f64 {
    let v = gray8(f);
    let w = f.width() as usize;
    let (mut s, mut s2, mut n) = (0.0, 0.0, 0.0);
    for yy in y - r..=y + r {
        for xx in x - r..=x + r {
            let p = v[yy * w + xx] as f64;
            s += p;
            s2 += p * p;
            n += 1.0;
        }
    }
    s2 / n - (s / n) * (s / n)
}

#[test]
fn sharpest_frame_is_nearest_the_true_depth_and_blur_grows_with_defocus() {
    let s = sim::render(&SimConfig {
        noise: false,
        ..small(Scene::Surface, 11)
    })
    .unwrap();
    let t = &s.truth;
    let w = t.width as usize;
    let iqm: Vec<Vec<u32>> = s
        .frames
        .iter()
        .map(|f| iqm_map_reference(&f.view(), &FocusParams::default()))
        .collect();
    let (mut tested, mut near, mut monotone) = (0, 0, 0);
    for y in (8..t.height as usize - 8).step_by(9) {
        for x in (8..w - 8).step_by(9) {
            let p = y * w + x;
            if !t.depth_mask[p] {
                continue;
            }
            let z = t.depth_um[p] as f64;
            tested += 1;
            // Sharpest by IQM and by local variance.
            let best = (0..s.frames.len()).max_by_key(|&i| iqm[i][p]).unwrap();
            let nearest = (0..s.frames.len())
                .min_by(|&a, &b| {
                    (t.plane_z_um[a] - z)
                        .abs()
                        .total_cmp(&(t.plane_z_um[b] - z).abs())
                })
                .unwrap();
            if best.abs_diff(nearest) <= 1 {
                near += 1;
            }
            // Variance falls as the focus moves away: at the nearest plane, 3
            // planes off and 8 planes off (on whichever side stays in range).
            let off = |k: usize| {
                if nearest + k < s.frames.len() {
                    nearest + k
                } else {
                    nearest - k
                }
            };
            let v: Vec<f64> = [0, 3, 8]
                .iter()
                .map(|&k| local_variance(&s.frames[off(k)], x, y, 3))
                .collect();
            if v[0] > v[1] && v[1] > v[2] {
                monotone += 1;
            }
        }
    }
    assert!(tested > 100, "{tested} pixels tested");
    let (near, monotone) = (near as f64 / tested as f64, monotone as f64 / tested as f64);
    assert!(
        near > 0.9,
        "sharpest frame within one plane of the truth at only {near:.3} of pixels"
    );
    assert!(
        monotone > 0.9,
        "blur grew with defocus at only {monotone:.3} of pixels"
    );
}

#[test]
fn truth_files_have_every_field_and_load_back() {
    let s = sim::render(&SimConfig {
        pipette: true,
        ..small(Scene::Microhand, 2)
    })
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    sim::write_stack(&s, dir.path()).unwrap();
    for i in 0..30 {
        assert!(dir.path().join(format!("frame_{i:03}.png")).is_file());
    }
    for f in [
        "truth.json",
        "truth_aif.png",
        "truth_depth.tif",
        "truth_mask.png",
    ] {
        assert!(dir.path().join(f).is_file(), "{f}");
    }
    assert!(!std::fs::read_dir(dir.path()).unwrap().any(|e| e
        .unwrap()
        .file_name()
        .to_string_lossy()
        .contains(".tmp")));
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("truth.json")).unwrap())
            .unwrap();
    for key in [
        "um_per_px",
        "swing_um",
        "planes",
        "plane_z_um",
        "fingers",
        "pipette",
        "spheres",
        "plane_index",
    ] {
        assert!(json.get(key).is_some(), "truth.json lacks {key}");
    }
    assert_eq!(json["plane_z_um"].as_array().unwrap().len(), 30);
    assert_eq!(json["fingers"].as_array().unwrap().len(), 2);
    for f in json["fingers"].as_array().unwrap() {
        assert!(
            f["name"].is_string()
                && f["tip_um"].as_array().unwrap().len() == 3
                && f["inclination_deg"].is_number()
        );
    }
    assert!(json["pipette"]["tip_um"].is_array());
    let sp = &json["spheres"][0];
    assert!(sp["center_um"].as_array().unwrap().len() == 3 && sp["radius_um"].is_number());

    let json_text = std::fs::read_to_string(dir.path().join("truth.json")).unwrap();
    assert!(Truth::from_json(&json_text.replace("\"bit_depth\": 8", "\"bit_depth\": 40")).is_err());
    let back = Truth::load(dir.path()).unwrap();
    assert_eq!(back.aif, s.truth.aif);
    assert_eq!(back.depth_mask, s.truth.depth_mask);
    // serde_json parses floats to within an ulp, not always bit-exactly.
    assert_eq!(back.fingers.len(), s.truth.fingers.len());
    for (a, b) in back.fingers.iter().zip(&s.truth.fingers) {
        assert_eq!(a.name, b.name);
        for k in 0..3 {
            assert!((a.tip_um[k] - b.tip_um[k]).abs() < 1e-9);
        }
        assert!((a.inclination_deg - b.inclination_deg).abs() < 1e-9);
    }
    assert_eq!(back.plane_index, s.truth.plane_index);
    let same = back
        .depth_um
        .iter()
        .zip(&s.truth.depth_um)
        .all(|(a, b)| a == b || (a.is_nan() && b.is_nan()));
    assert!(same, "depth TIFF round trip");
    // Frames read back as written.
    let f0 = image::open(dir.path().join("frame_000.png"))
        .unwrap()
        .into_luma8();
    assert_eq!(f0.as_raw().as_slice(), gray8(&s.frames[0]));
}

#[test]
fn microhand_fingers_are_paper_b_layout() {
    let s = sim::render(&small(Scene::Microhand, 4)).unwrap();
    let t = &s.truth;
    let (l, r) = (&t.fingers[0], &t.fingers[1]);
    assert_eq!((l.name.as_str(), r.name.as_str()), ("left", "right"));
    assert!(l.tip_um[0] < r.tip_um[0]);
    // Tips up: the base runs down the image (direction near 90°), leaning
    // toward each other (the left finger's base is further left).
    assert!(l.direction_deg > 90.0 && l.direction_deg < 110.0);
    assert!(r.direction_deg < 90.0 && r.direction_deg > 70.0);
    assert!(l.inclination_deg > 0.0 && r.inclination_deg > 0.0);
    let needles = sim::render(&SimConfig {
        swing_um: 240.0,
        frame: 2,
        ..small(Scene::Needles, 4)
    })
    .unwrap();
    let (lo, up) = (&needles.truth.fingers[0], &needles.truth.fingers[1]);
    assert_eq!((lo.name.as_str(), up.name.as_str()), ("lower", "upper"));
    let dz = up.tip_um[2] - lo.tip_um[2];
    assert!(
        (100.0..=200.0).contains(&dz),
        "paper A: 100–200 µm apart in z, got {dz}"
    );
    assert!(up.tip_um[1] < lo.tip_um[1]);
    // From the right: the base direction points along +x.
    assert!(lo.direction_deg.abs() < 10.0 && up.direction_deg.abs() < 10.0);
}

#[test]
fn motion_ghosts_and_vibration_jitters() {
    let still = sim::render(&SimConfig {
        noise: false,
        ..small(Scene::Microhand, 8)
    })
    .unwrap();
    let mut cfg = SimConfig {
        noise: false,
        ..small(Scene::Microhand, 8)
    };
    cfg.motion.glass_um_s = [100.0, 0.0, 0.0];
    let moving = sim::render(&cfg).unwrap();
    // The truth describes the middle of the sweep, so the poses agree...
    assert_eq!(
        moving.truth.fingers[0].tip_um,
        still.truth.fingers[0].tip_um
    );
    assert_eq!(moving.truth.fingers[0].velocity_um_s, [100.0, 0.0, 0.0]);
    // ...while the first and last frames see the fingers moved.
    assert_ne!(moving.frames[0], still.frames[0]);
    assert_ne!(moving.frames[29], still.frames[29]);

    let shaky = sim::render(&SimConfig {
        vibration_um: 0.5,
        ..small(Scene::Surface, 8)
    })
    .unwrap();
    let d = shaky.truth.plane_um;
    let dev: Vec<f64> = shaky
        .truth
        .plane_z_um
        .iter()
        .enumerate()
        .map(|(i, z)| z - i as f64 * d)
        .collect();
    assert!(
        dev.iter().any(|e| e.abs() > 0.05) && dev.iter().all(|e| e.abs() < 2.5),
        "{dev:?}"
    );
}

/// Accuracy guard of the CPU stacker on a small noisy surface scene
/// (128×128, SWING 40 µm, FRAME 1: 30 planes of 1.33 µm, 8-bit with noise).
/// Measured when written: depth RMSE 0.815 µm (0.61 planes; a few hundred
/// outlier pixels dominate it), MAE 0.20 µm, bias +0.03 µm, 99.5 % within
/// one plane, RMSE of the 50 % most confident 0.17 µm, AIF PSNR 44.8 dB,
/// SSIM 0.991. The bounds are a little looser: a regression guard.
#[test]
fn cpu_stacker_depth_accuracy_on_the_surface_scene() {
    let s = sim::render(&small(Scene::Surface, 21)).unwrap();
    let result = s.run_stacker(Backend::Cpu).unwrap();
    let r = evaluate(&s.truth, &result).unwrap();
    let d = r.depth;
    println!("{}", serde_json::to_string_pretty(&r).unwrap());
    assert!(d.pixels > 128 * 128 * 9 / 10);
    assert!(
        d.rmse_um < 0.95,
        "depth RMSE {:.3} µm ({:.3} planes)",
        d.rmse_um,
        d.rmse_planes
    );
    assert!(d.mae_um < 0.25, "depth MAE {:.3} µm", d.mae_um);
    assert!(d.bias_um.abs() < 0.1, "bias {:.3} µm", d.bias_um);
    assert!(
        d.within_one_plane > 0.99,
        "within one plane {:.4}",
        d.within_one_plane
    );
    assert!(
        d.confident_50_rmse_um < 0.2,
        "confident 50 % RMSE {:.3}",
        d.confident_50_rmse_um
    );
    assert!(
        d.confident_50_rmse_um <= d.confident_80_rmse_um && d.confident_80_rmse_um <= d.rmse_um
    );
    assert!(r.aif.psnr_db > 43.0 && r.aif.ssim > 0.985, "{:?}", r.aif);
}

/// The figures for the report: 512×512, SWING 80, FRAME 2, 8-bit, noise.
/// `cargo test --release --test sim -- --ignored --nocapture`
#[test]
#[ignore]
fn report_surface_512() {
    for seed in [1u64, 2, 3] {
        let cfg = SimConfig {
            seed,
            ..SimConfig::default()
        };
        let t0 = std::time::Instant::now();
        let s = sim::render(&cfg).unwrap();
        let render_s = t0.elapsed().as_secs_f64();
        let result = s.run_stacker(Backend::Cpu).unwrap();
        let r = evaluate(&s.truth, &result).unwrap();
        println!(
            "seed {seed}: render {render_s:.2} s\n{}",
            serde_json::to_string_pretty(&r).unwrap()
        );
    }
}

/// The occlusion scene: the plate's depth where it covers, the specimen's
/// elsewhere, every pixel in the mask; in a frame focused on the specimen
/// the plate's blur darkens the specimen beside its edge (a halo the truth
/// AIF lacks), and the halo metric finds that edge; the truth AIF has none.
#[test]
fn occlusion_plate_blur_spreads_over_the_specimen() {
    let cfg = SimConfig {
        width: 160,
        height: 128,
        noise: false,
        ..small(Scene::Occlusion, 2)
    };
    let s = sim::render(&cfg).unwrap();
    let t = &s.truth;
    let occ = t.occluder.clone().expect("the occluder's truth");
    let back = t.surface.clone().unwrap().z_min_um;
    assert!(occ.z_um > back + 10.0 * t.plane_um);
    assert_eq!(t.mask_pixels, 160 * 128);
    let w = 160usize;
    let px = |x: usize| (x as f64 + 0.5) * t.um_per_px;
    let edge = (occ.edge_x_um / t.um_per_px) as usize;
    let row = 10 * w; // y = 10 is far from the disc
    assert_eq!(t.depth_um[row + edge - 2], occ.z_um as f32);
    assert_eq!(t.depth_um[row + edge + 2], back as f32);
    assert!(px(edge - 2) < occ.edge_x_um && px(edge + 2) > occ.edge_x_um);
    // The frame nearest the specimen's depth, against the truth AIF, over
    // a strip 2..=6 px right of the edge: darker (the plate's blur).
    let k = (back / t.plane_um).round() as usize;
    let i = t.plane_index.iter().position(|&p| p == k).unwrap();
    let mean = |f: &Frame| {
        let v = gray8(f);
        let (mut s, mut n) = (0.0, 0);
        for y in 0..128 {
            for x in edge + 2..=edge + 6 {
                s += v[y * w + x] as f64;
                n += 1;
            }
        }
        s / n as f64
    };
    assert!(
        mean(&s.frames[i]) < 0.9 * mean(&t.aif),
        "frame {} vs truth {}",
        mean(&s.frames[i]),
        mean(&t.aif)
    );
    let exact = allfocus::eval::halo_for_truth(t, &t.aif).unwrap().unwrap();
    assert_eq!(exact.halo_width_px, 0);
    let frame = allfocus::eval::halo_for_truth(t, &s.frames[i])
        .unwrap()
        .unwrap();
    assert!(frame.halo_width_px >= 3, "{frame:?}");
}
