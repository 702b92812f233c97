//! The hand module: paper A's Eq. (2)–(3) on hand-made vectors, the Jacobian
//! fit against exact synthetic data, the simulated devices, typed device
//! errors, and the whole setup on a seeded simulated rig.

use allfocus::hand::calib::{self, fit_jacobian, Calibration, CalibrationOptions};
use allfocus::hand::fam::{
    self, check_eq3, coefficients_to_volts, realign_hint, solve_coefficients, FineAdjustOptions,
};
use allfocus::hand::sensor::{LocateSensor, TipSensor, TruthSensor};
use allfocus::hand::sim::{SimBank, SimRig, SimRigParams};
use allfocus::hand::{servo, Needle, Rig, ServoOptions};
use allfocus::sim::rng::Rng;
use allfocus::Error;

/// Non-orthogonal FAM-like workspace vectors (µm).
const T: [[f64; 3]; 3] = [
    [-30.0, 12.0, -240.0],
    [25.0, 320.0, -10.0],
    [170.0, -35.0, 20.0],
];

/// d = α·t1 − β·t2 − γ·t3, written out (Eq. 2).
fn compose(c: [f64; 3], t: [[f64; 3]; 3]) -> [f64; 3] {
    std::array::from_fn(|i| c[0] * t[0][i] - c[1] * t[1][i] - c[2] * t[2][i])
}

#[test]
fn eq2_recovers_coefficients_and_eq3_accepts_feasible() {
    for c in [
        [0.5, 0.1, -0.2],
        [0.0, -0.5, 0.5],
        [1.0, 0.5, -0.5],
        [0.37, -0.41, 0.03],
    ] {
        let d = compose(c, T);
        let got = solve_coefficients(d, T).unwrap();
        for k in 0..3 {
            assert!((got[k] - c[k]).abs() < 1e-12, "{got:?} vs {c:?}");
        }
        let chk = check_eq3(got);
        assert!(chk.feasible, "{c:?}: {:?}", chk.violations);
    }
}

#[test]
fn eq3_rejects_each_bound() {
    let cases = [
        ([-0.1, 0.0, 0.0], "α", "< 0"),
        ([1.1, 0.0, 0.0], "α", "> 1"),
        ([0.5, -0.6, 0.0], "β", "< −½"),
        ([0.5, 0.6, 0.0], "β", "> ½"),
        ([0.5, 0.0, -0.51], "γ", "< −½"),
        ([0.5, 0.0, 0.7], "γ", "> ½"),
    ];
    for (c, name, bound) in cases {
        let got = solve_coefficients(compose(c, T), T).unwrap();
        let chk = check_eq3(got);
        assert!(!chk.feasible, "{c:?} passed");
        assert_eq!(chk.violations.len(), 1, "{:?}", chk.violations);
        assert!(
            chk.violations[0].starts_with(name) && chk.violations[0].ends_with(bound),
            "{c:?}: {:?}",
            chk.violations
        );
    }
}

#[test]
fn eq2_detects_degenerate_workspaces() {
    // t3 in the plane of t1 and t2.
    let t3 = std::array::from_fn(|i| 0.3 * T[0][i] + 0.7 * T[1][i]);
    let e = solve_coefficients([1.0, 2.0, 3.0], [T[0], T[1], t3]).unwrap_err();
    assert!(
        matches!(&e, Error::InvalidParameter(m) if m.contains("degenerate")),
        "{e}"
    );
    // A piezo that moved nothing.
    let e = solve_coefficients([1.0, 2.0, 3.0], [T[0], [0.0; 3], T[2]]).unwrap_err();
    assert!(matches!(e, Error::InvalidParameter(_)));
    // Not finite.
    assert!(solve_coefficients([f64::NAN, 0.0, 0.0], T).is_err());
}

#[test]
fn coefficients_map_to_documented_volts() {
    assert_eq!(coefficients_to_volts([0.0, 0.0, 0.0]), fam::REST_VOLTS);
    assert_eq!(coefficients_to_volts([1.0, 0.5, -0.5]), [150.0, 0.0, 150.0]);
    assert_eq!(
        coefficients_to_volts([0.5, -0.25, 0.25]),
        [75.0, 112.5, 37.5]
    );
}

#[test]
fn realign_hint_makes_eq3_hold() {
    let c = [0.6, -0.8, 0.2];
    let d = compose(c, T);
    let c0 = solve_coefficients(d, T).unwrap();
    let hint = realign_hint(d, T, c0, 0.05);
    assert!(hint.message.contains("β"), "{}", hint.message);
    assert!(hint.message.contains("by hand"), "{}", hint.message);
    // After the operator moves the upper needle by `move_um`, d shrinks by it.
    let d2: [f64; 3] = std::array::from_fn(|i| d[i] - hint.move_um[i]);
    let c2 = solve_coefficients(d2, T).unwrap();
    assert!(check_eq3(c2).feasible, "{c2:?}");
    // The move is what the β excess needs: 0.3·|t2| ≈ 97 µm, mostly in y.
    let m = hint.move_um;
    assert!(m[1] > 80.0 && m[1] < 120.0, "{m:?}");
}

fn random_jacobian(rng: &mut Rng) -> ([[f64; 3]; 3], [f64; 3]) {
    let j = std::array::from_fn(|_| std::array::from_fn(|_| rng.range(-3.0, 3.0)));
    let x0 = std::array::from_fn(|_| rng.range(-100.0, 100.0));
    (j, x0)
}

fn apply(j: &[[f64; 3]; 3], x0: [f64; 3], p: [f64; 3]) -> [f64; 3] {
    std::array::from_fn(|i| x0[i] + j[i][0] * p[0] + j[i][1] * p[1] + j[i][2] * p[2])
}

#[test]
fn jacobian_recovered_exactly_from_noiseless_samples() {
    let mut rng = Rng::new(11);
    for _ in 0..5 {
        let (j, x0) = random_jacobian(&mut rng);
        let samples: Vec<_> = (0..25)
            .map(|_| {
                let p = std::array::from_fn(|_| rng.range(0.0, 20.0));
                (p, apply(&j, x0, p))
            })
            .collect();
        let fit = fit_jacobian(&samples).unwrap();
        for r in 0..3 {
            assert!((fit.offset_um[r] - x0[r]).abs() < 1e-9);
            for c in 0..3 {
                assert!(
                    (fit.jacobian[r][c] - j[r][c]).abs() < 1e-9,
                    "{:?} vs {j:?}",
                    fit.jacobian
                );
            }
        }
    }
}

#[test]
fn jacobian_noisy_recovery_within_bound() {
    let mut rng = Rng::new(12);
    let (j, x0) = random_jacobian(&mut rng);
    let sigma = 0.1;
    let samples: Vec<_> = (0..25)
        .map(|_| {
            let p = std::array::from_fn(|_| rng.range(0.0, 20.0));
            let x = apply(&j, x0, p);
            (
                p,
                std::array::from_fn(|i| x[i] + sigma * rng.gauss() as f64),
            )
        })
        .collect();
    let fit = fit_jacobian(&samples).unwrap();
    // σ_J ≈ σ / (σ_p·√n) = 0.1 / (5.8·5) ≈ 0.0035 µm/µm; 6σ.
    for r in 0..3 {
        for c in 0..3 {
            assert!(
                (fit.jacobian[r][c] - j[r][c]).abs() < 0.02,
                "{:?} vs {j:?}",
                fit.jacobian
            );
        }
    }
    // The residual of the fit is the noise: RMS ≈ σ·√3·√((n−4)/n).
    let rms = (samples
        .iter()
        .map(|(p, x)| {
            let y = apply(&fit.jacobian, fit.offset_um, *p);
            (0..3).map(|i| (y[i] - x[i]).powi(2)).sum::<f64>()
        })
        .sum::<f64>()
        / samples.len() as f64)
        .sqrt();
    assert!(
        rms > 0.5 * sigma * 3f64.sqrt() && rms < 1.5 * sigma * 3f64.sqrt(),
        "{rms}"
    );
}

#[test]
fn rank_deficient_samples_are_rejected() {
    let mut rng = Rng::new(13);
    let (j, x0) = random_jacobian(&mut rng);
    // Channel 3 never moves: the samples span a plane.
    let samples: Vec<_> = (0..25)
        .map(|_| {
            let p = [rng.range(0.0, 20.0), rng.range(0.0, 20.0), 10.0];
            (p, apply(&j, x0, p))
        })
        .collect();
    let e = fit_jacobian(&samples).unwrap_err();
    assert!(
        matches!(&e, Error::InvalidParameter(m) if m.contains("rank-deficient")),
        "{e}"
    );
    let e = fit_jacobian(&samples[..3]).unwrap_err();
    assert!(matches!(e, Error::InvalidParameter(_)));
}

#[test]
fn command_inverts_the_jacobian_within_limits_and_round_trips_json() {
    let cal = Calibration {
        needle: Needle::Lower,
        jacobian: [[2.0, 0.3, -0.2], [-0.4, 1.8, 0.1], [0.2, -0.1, 1.0]],
        offset_um: [100.0, 200.0, 40.0],
        rest_displacement_um: [9.0, 10.0, 11.0],
        limits_um: [[0.0, 20.0], [0.5, 20.5], [1.0, 21.0]],
    };
    let delta = [5.0, -7.0, 3.0];
    let cmd = cal.command(delta).unwrap();
    let moved = cal.predict(cmd.displacement_um);
    let rest = cal.predict(cal.rest_displacement_um);
    for i in 0..3 {
        assert!((moved[i] - rest[i] - delta[i]).abs() < 1e-9);
        let [lo, hi] = cal.limits_um[i];
        let v = 150.0 * (cmd.displacement_um[i] - lo) / (hi - lo);
        assert!((cmd.volts[i] - v).abs() < 1e-9 && (0.0..=150.0).contains(&cmd.volts[i]));
    }
    let e = cal.command([100.0, 0.0, 0.0]).unwrap_err();
    assert!(
        matches!(&e, Error::InvalidParameter(m) if m.contains("channel 0")),
        "{e}"
    );
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("cal.json");
    cal.save(&path).unwrap();
    assert_eq!(Calibration::load(&path).unwrap(), cal);
    assert!(Calibration::load(dir.path().join("missing.json")).is_err());
}

#[test]
fn simulated_piezo_has_hysteresis_and_the_servo_beats_it() {
    let mut rig = SimRig::new(SimRigParams {
        width: 128,
        height: 128,
        ..SimRigParams::default()
    })
    .unwrap();
    let bank = rig.module(Needle::Lower);
    let stroke = 20.0;
    bank.apply(0, 0.0).unwrap();
    bank.apply(0, 75.0).unwrap();
    let up = allfocus::hand::read_gauge(bank, 0, 50).unwrap();
    bank.apply(0, 150.0).unwrap();
    bank.apply(0, 75.0).unwrap();
    let down = allfocus::hand::read_gauge(bank, 0, 50).unwrap();
    // Loop width h·2r/(1−r)·stroke = 0.15·0.5/0.75·20 = 2 µm at mid-range.
    assert!((down - up - 2.0).abs() < 0.1, "up {up}, down {down}");
    let v = servo(bank, 0, 7.5, stroke / 150.0, &ServoOptions::default()).unwrap();
    let g = allfocus::hand::read_gauge(bank, 0, 50).unwrap();
    assert!((g - 7.5).abs() < 0.05, "{g} at {v} V");
    assert!(bank.apply(0, 151.0).is_err());
    assert!(bank.apply(3, 10.0).is_err());
    let e = servo(bank, 0, 25.0, stroke / 150.0, &ServoOptions::default()).unwrap_err();
    assert!(
        matches!(&e, Error::Device(m) if m.contains("cannot reach")),
        "{e}"
    );
}

fn small_rig(stuck: Option<(SimBank, usize)>) -> SimRig {
    SimRig::new(SimRigParams {
        seed: 3,
        stuck,
        ..SimRigParams::default()
    })
    .unwrap()
}

#[test]
fn a_fam_piezo_that_does_not_move_is_a_device_error() {
    let mut rig = small_rig(Some((SimBank::Fam, 0)));
    let mut sensor = TruthSensor::new(1, 0.3, 0.5);
    let opts = FineAdjustOptions {
        workspace_steps: 2,
        ..FineAdjustOptions::default()
    };
    let e = fam::fine_adjust(&mut rig, &mut sensor, &opts, &mut |_| {}).unwrap_err();
    assert!(
        matches!(&e, Error::Device(m) if m.contains("PZT1") && m.contains("does not move")),
        "{e}"
    );
}

#[test]
fn a_module_piezo_that_does_not_move_is_a_device_error() {
    let mut rig = small_rig(Some((SimBank::LowerModule, 2)));
    let tip = rig.true_tip(Needle::Lower);
    let mut sensor = TruthSensor::new(1, 0.3, 0.5);
    let e = calib::calibrate(
        &mut rig,
        &mut sensor,
        Needle::Lower,
        tip,
        &CalibrationOptions::default(),
        &mut |_| {},
    )
    .unwrap_err();
    assert!(
        matches!(&e, Error::Device(m) if m.contains("channel 2") && m.contains("does not move")),
        "{e}"
    );
    assert_eq!(rig.renders(), 0, "it stopped before any sweep");
}

#[test]
fn a_tip_lost_from_view_is_not_found() {
    let mut rig = small_rig(None);
    let mut tip = rig.true_tip(Needle::Lower);
    // The guess is 200 µm off in z: the sweep around it does not hold the tip.
    tip[2] += 200.0;
    let mut sensor = TruthSensor::new(1, 0.3, 0.5);
    let e = calib::calibrate(
        &mut rig,
        &mut sensor,
        Needle::Lower,
        tip,
        &CalibrationOptions::default(),
        &mut |_| {},
    )
    .unwrap_err();
    assert!(
        matches!(&e, Error::NotFound(m) if m.contains("lower")),
        "{e}"
    );
    // A wide sweep that misses both needles fails the fine adjustment the same way.
    let opts = FineAdjustOptions {
        wide: allfocus::hand::SweepSpec {
            z0_um: 1000.0,
            swing_um: 100.0,
            frame: 1,
        },
        ..FineAdjustOptions::default()
    };
    let e = fam::fine_adjust(&mut rig, &mut sensor, &opts, &mut |_| {}).unwrap_err();
    assert!(matches!(e, Error::NotFound(_)), "{e}");
}

/// The thresholds of [`full_setup`].
struct Bounds {
    /// |true residual| per axis, µm (docs/accuracy.md: ≤ 3).
    residual_um: f64,
    /// |measured − true residual| per axis, µm.
    measured_um: f64,
    /// |measured − true FAM direction| (unit vectors).
    direction: f64,
    /// Mean re-projection error, µm (≤ 1).
    reprojection_um: f64,
    /// Mean instruction error, µm (≤ 2).
    instruction_um: f64,
    /// |Ĵ − J| / |J|.
    jacobian: f64,
}

/// Fine adjustment then calibration on one seeded rig; the figures of
/// docs/accuracy.md with a margin.
fn full_setup<S: TipSensor>(sensor: &mut S, seed: u64, b: Bounds) {
    let mut rig = SimRig::new(SimRigParams {
        seed,
        ..SimRigParams::default()
    })
    .unwrap();
    let fa =
        fam::fine_adjust(&mut rig, sensor, &FineAdjustOptions::default(), &mut |_| {}).unwrap();
    assert!(fa.feasible, "seed {seed}: {:?}", fa.hint);
    let (u, l) = (rig.true_tip(Needle::Upper), rig.true_tip(Needle::Lower));
    for i in 0..3 {
        let truth = l[i] - u[i];
        assert!(
            truth.abs() <= b.residual_um,
            "seed {seed}: true residual {:?}",
            [l[0] - u[0], l[1] - u[1], l[2] - u[2]]
        );
        assert!(
            (fa.residual_um[i] - truth).abs() <= b.measured_um,
            "measured {:?} vs true {truth}",
            fa.residual_um
        );
    }
    // The measured workspace directions (tip µm per gauge µm) are those of
    // the hidden FAM (the vectors' lengths are the gauge ranges,
    // which hysteresis makes shorter than the nominal strokes).
    for k in 0..3 {
        let m = fa.workspace[k].per_gauge_um;
        let e = (0..3)
            .map(|i| (m[i] - rig.fam_dirs[k][i]).powi(2))
            .sum::<f64>()
            .sqrt();
        assert!(
            e < b.direction,
            "t{}: {m:?} vs {:?}",
            k + 1,
            rig.fam_dirs[k]
        );
    }
    let opts = CalibrationOptions {
        clear_fam_volts: Some(fam::clear_volts(&fa)),
        seed,
        ..CalibrationOptions::default()
    };
    let rep = calib::calibrate(
        &mut rig,
        sensor,
        Needle::Lower,
        fa.initial_lower_um,
        &opts,
        &mut |_| {},
    )
    .unwrap();
    assert_eq!(rep.samples.len(), 25);
    assert!(
        rep.reprojection_error_um.mean <= b.reprojection_um,
        "{:?}",
        rep.reprojection_error_um
    );
    assert!(
        rep.instruction_error_um.mean <= b.instruction_um,
        "{:?}",
        rep.instruction_error_um
    );
    // The fitted Jacobian is the hidden one within 5 % of its norm.
    let jt = rig.modules[1].jacobian;
    let jn = jt.iter().flatten().map(|v| v * v).sum::<f64>().sqrt();
    let de = (0..3)
        .flat_map(|r| (0..3).map(move |c| (r, c)))
        .map(|(r, c)| (rep.calibration.jacobian[r][c] - jt[r][c]).powi(2))
        .sum::<f64>()
        .sqrt();
    assert!(
        de < b.jacobian * jn,
        "{:?} vs {jt:?}",
        rep.calibration.jacobian
    );
}

/// The procedures alone, with the ground-truth double (σ 0.3 µm in x, y,
/// 0.5 µm in z): tight bounds.
#[test]
fn full_setup_with_the_truth_double() {
    let b = Bounds {
        residual_um: 2.0,
        measured_um: 2.0,
        direction: 0.02,
        reprojection_um: 0.9,
        instruction_um: 1.2,
        jacobian: 0.03,
    };
    full_setup(&mut TruthSensor::new(5, 0.3, 0.5), 1, b);
}

/// The whole setup through the real locators (silhouette, background
/// subtraction, template + edge-spread tip + partial IQM). A regression
/// guard at what the procedure reaches today on seed 1 with a margin
/// (docs/accuracy.md: re-projection 0.36 µm, instruction 0.35 µm, measured
/// residual within 0.91 µm of the true one, Jacobian within 2.8 %), inside
/// the figures
/// (3 µm, 1 µm, 2 µm).
#[test]
fn full_setup_with_locate() {
    let b = Bounds {
        residual_um: 2.5,
        measured_um: 2.0,
        direction: 0.15,
        reprojection_um: 0.6,
        instruction_um: 0.7,
        jacobian: 0.05,
    };
    full_setup(&mut LocateSensor::default(), 1, b);
}
