//! The pick-and-place controller (paper B §4.3): its transitions on scripted
//! measurements, simulated trials end to end, and the abort path.

use allfocus::control::run::{judge, TrialResult};
use allfocus::control::{
    run_pick, AbortReason, AifSensor, Command, Hand, Microscope, Observation, PickController,
    PickParams, RigParams, Sensor, SimRig, SphereObs, State, SweepData, TruthSensor,
    TruthSensorParams, Verdict,
};

/// A kinematic script of the hand and sphere: commands move the tips
/// exactly; the sphere follows the fingers while squeezed between them,
/// unless the script says the grasp fails.
struct Script {
    left: [f64; 3],
    right: [f64; 3],
    sphere: [f64; 3],
    d: f64,
    held: bool,
    /// The sphere never comes along (a grasp that does not hold).
    slips: bool,
    /// The fingers close through the sphere (it is not between them).
    ghost: bool,
    /// Releases after which the sphere sticks to the left finger.
    sticky_releases: u32,
    stuck: bool,
    /// Sweeps in which the left finger is not found.
    lose_left: std::ops::Range<usize>,
    /// The hand ignores every command.
    frozen: bool,
    t: usize,
}

impl Script {
    fn new(d: f64) -> Self {
        Script {
            left: [150.0, 120.0, 30.0],
            right: [170.0, 121.0, 34.0],
            sphere: [50.0, 60.0, 31.0],
            d,
            held: false,
            slips: false,
            ghost: false,
            sticky_releases: 0,
            stuck: false,
            lose_left: 0..0,
            frozen: false,
            t: 0,
        }
    }

    fn obs(&self) -> Observation {
        let lost = self.lose_left.contains(&self.t);
        Observation {
            time_s: self.t as f64 / 15.0,
            left: (!lost).then_some(self.left),
            right: Some(self.right),
            spheres: vec![SphereObs {
                center_um: self.sphere,
                diameter_um: self.d,
            }],
            sweep_z_um: [0.0, 78.7],
            fov_um: [256.0, 205.0],
            plane_um: 80.0 / 60.0,
        }
    }

    fn apply(&mut self, c: &Command) {
        self.t += 1;
        let Command::Move {
            stage_um,
            finger_um,
        } = c
        else {
            return;
        };
        if self.frozen {
            return;
        }
        for i in 0..3 {
            self.left[i] += stage_um[i];
            self.right[i] += stage_um[i] + finger_um[i];
        }
        let between = !self.ghost
            && (self.sphere[0] - self.left[0] - self.d / 2.0).abs() < 3.5
            && (self.sphere[1] - self.left[1]).abs() < self.d / 4.0;
        // The glass stops at the sphere.
        if between && (self.held || self.stuck || self.right[0] - self.left[0] < self.d) {
            self.right[0] = self.right[0].max(self.left[0] + self.d);
        }
        let squeezed = between && self.right[0] - self.left[0] <= self.d + 0.01;
        if self.stuck {
            self.sphere[0] = self.left[0] + self.d / 2.0;
            self.sphere[1] = self.left[1];
            // A downward stroke of the right finger while touching frees it.
            if finger_um[2] < -1.0 && self.right[0] - self.left[0] < self.d + 2.0 {
                self.stuck = false;
            }
        } else if self.held {
            if self.right[0] - self.left[0] > self.d + 1.0 {
                self.held = false;
                if self.sticky_releases > 0 {
                    self.sticky_releases -= 1;
                    self.stuck = true;
                }
            } else {
                for (s, d) in self.sphere.iter_mut().zip(stage_um) {
                    *s += d;
                }
            }
        } else if squeezed && !self.slips && finger_um[0] < 0.0 {
            self.held = true;
        }
    }

    /// Runs to the end; returns the states visited and the commands.
    fn run(&mut self, params: PickParams) -> (Vec<State>, Vec<Command>, PickController) {
        let mut ctl = PickController::new(params).unwrap();
        let (mut states, mut cmds) = (vec![ctl.state().clone()], Vec::new());
        for _ in 0..2000 {
            let c = ctl.step(&self.obs());
            self.apply(&c);
            cmds.push(c);
            if states.last() != Some(ctl.state()) {
                states.push(ctl.state().clone());
            }
            if ctl.state().is_terminal() {
                break;
            }
        }
        (states, cmds, ctl)
    }
}

fn names(states: &[State]) -> Vec<&'static str> {
    states.iter().map(|s| s.name()).collect()
}

fn max_step(cmds: &[Command]) -> f64 {
    let n = |v: &[f64; 3]| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    cmds.iter()
        .map(|c| match c {
            Command::Move {
                stage_um,
                finger_um,
            } => n(stage_um).max(n(finger_um)),
            _ => 0.0,
        })
        .fold(0.0, f64::max)
}

#[test]
fn scripted_cycle_visits_every_step_in_order_within_the_speed_limit() {
    let mut s = Script::new(30.0);
    let start = s.sphere;
    let (states, cmds, ctl) = s.run(PickParams::default());
    assert_eq!(
        names(&states),
        [
            "check",
            "align-z",
            "open",
            "pre-grasp",
            "advance",
            "close",
            "lift",
            "transport",
            "lower",
            "release",
            "probe",
            "retreat",
            "verify",
            "done"
        ]
    );
    assert!(matches!(
        ctl.state(),
        State::Done(Verdict::Placed { error_um }) if *error_um < 1.0
    ));
    // 100 µm/s at 15 AIF/s.
    let limit = 100.0 / 15.0 + 1e-9;
    assert!(max_step(&cmds) <= limit, "{} > {limit}", max_step(&cmds));
    assert!(
        (s.sphere[0] - start[0] - 100.0).abs() < 1.0,
        "{:?}",
        s.sphere
    );
    assert!((s.sphere[2] - start[2]).abs() < 1.5, "{:?}", s.sphere);
    // One diameter up, capped by the sweep: 30 µm here.
    assert!((ctl.plan().lift_um - 30.0).abs() < 1e-9);
    // Opened D + 5 wide, closed past the sphere by the fed-forward squeeze.
    let opened = cmds.iter().filter_map(|c| match c {
        Command::Move { finger_um, .. } if finger_um[0] != 0.0 => Some(finger_um[0]),
        _ => None,
    });
    assert!(opened.clone().any(|x| x > 0.0) && opened.clone().any(|x| x < 0.0));
}

#[test]
fn lost_tracking_aborts_after_the_limit_and_is_ridden_out_below_it() {
    let p = PickParams::default();
    let mut s = Script::new(30.0);
    s.lose_left = 20..20 + p.lost_limit as usize;
    let (_, _, ctl) = s.run(p.clone());
    assert!(
        matches!(ctl.state(), State::Done(Verdict::Placed { .. })),
        "{:?}",
        ctl.state()
    );

    let mut s = Script::new(30.0);
    s.lose_left = 20..200;
    let (_, cmds, ctl) = s.run(p.clone());
    match ctl.state() {
        State::Aborted(AbortReason::TrackingLost(m)) => assert!(m.contains("left"), "{m}"),
        other => panic!("{other:?}"),
    }
    assert_eq!(cmds.last(), Some(&Command::Halt));
    // Nothing moved while the finger was lost.
    let lost: Vec<_> = cmds[20..].iter().take(p.lost_limit as usize).collect();
    assert!(lost.iter().all(|c| **c == Command::Hold), "{lost:?}");
}

#[test]
fn a_grasp_that_does_not_hold_aborts() {
    // The sphere stays on the plate when the hand lifts.
    let mut s = Script::new(30.0);
    s.slips = true;
    let (states, cmds, ctl) = s.run(PickParams::default());
    assert!(names(&states).contains(&"lift"));
    assert!(
        matches!(ctl.state(), State::Aborted(AbortReason::GraspFailed(m)) if m.contains("stayed")),
        "{:?}",
        ctl.state()
    );
    assert_eq!(cmds.last(), Some(&Command::Halt));
    // The fingers close through where the sphere should be.
    let mut s = Script::new(30.0);
    s.ghost = true;
    let (states, _, ctl) = s.run(PickParams::default());
    assert!(!names(&states).contains(&"lift"));
    assert!(
        matches!(ctl.state(), State::Aborted(AbortReason::GraspFailed(m)) if m.contains("past")),
        "{:?}",
        ctl.state()
    );
}

#[test]
fn a_stuck_sphere_is_pushed_off_and_the_cycle_ends_placed() {
    let mut s = Script::new(30.0);
    s.sticky_releases = 1;
    let (states, _, ctl) = s.run(PickParams::default());
    let n = names(&states);
    for want in ["probe", "return", "push-close", "push-down", "push-up"] {
        assert!(n.contains(&want), "{n:?}");
    }
    assert_eq!(ctl.pushes(), 1);
    assert!(
        matches!(ctl.state(), State::Done(Verdict::Placed { .. })),
        "{:?}",
        ctl.state()
    );
    // Without the push-off strategy the same cycle aborts as stuck.
    let mut s = Script::new(30.0);
    s.sticky_releases = 1;
    let p = PickParams {
        push_off: false,
        ..PickParams::default()
    };
    let (_, _, ctl) = s.run(p);
    assert_eq!(ctl.state(), &State::Aborted(AbortReason::Stuck));
}

#[test]
fn objects_outside_the_sweep_and_a_frozen_hand_abort() {
    let mut s = Script::new(30.0);
    s.sphere[2] = 90.0;
    let (states, cmds, ctl) = s.run(PickParams::default());
    assert_eq!(names(&states), ["check", "aborted"]);
    assert!(
        matches!(ctl.state(), State::Aborted(AbortReason::NotInSweep(m)) if m.contains("sphere"))
    );
    assert!(cmds[..cmds.len() - 1].iter().all(|c| *c == Command::Hold));

    let mut s = Script::new(30.0);
    s.frozen = true;
    let p = PickParams {
        state_timeout_s: 2.0,
        ..PickParams::default()
    };
    let (_, _, ctl) = s.run(p);
    assert_eq!(
        ctl.state(),
        &State::Aborted(AbortReason::Timeout("align-z".into()))
    );
}

fn sim_trial(d: f64, seed: u64, rig: RigParams, sensor: &mut dyn Sensor) -> TrialResult {
    let params = PickParams::default();
    let mut r = SimRig::new(d, seed, rig).unwrap();
    let report = run_pick(&mut r, sensor, &params, 600, |_, _| Ok(())).unwrap();
    judge(&r, seed, &params, report)
}

/// One seeded trial per paper B size, rendered and measured by the real
/// AIF sensor (stack + LTPM + spheres) end to end.
#[test]
fn simulated_trial_end_to_end_per_sphere_size() {
    for (d, seed) in [(96.0, 1), (55.0, 1), (20.0, 1)] {
        let mut sensor = AifSensor::default();
        let t = sim_trial(d, seed, RigParams::default(), &mut sensor);
        assert!(
            t.success,
            "{d} µm: {:?} {:?}",
            t.cause, t.report.final_state
        );
        let e = t.error_um.unwrap();
        assert!(e <= (d / 5.0).max(4.0), "{d} µm: placed {e} µm off");
        // At most 100 µm/s: a 100 µm transport takes 1 s at least.
        assert!(t.report.cycle_s > 1.0 + 2.0 * t.report.plan.lift_um / 100.0);
    }
}

/// The physics with the ground-truth test double: the default rig reaches
/// the 95 %, and doubled vibration and adhesion hurt the 20 µm
/// sphere (adhesion ∝ 1/D) far more than the 96 µm one.
#[test]
fn physics_makes_small_spheres_fail_more_under_doubled_noise() {
    let rig = RigParams {
        render: false,
        ..RigParams::default()
    };
    let rate = |d: f64, rig: &RigParams| {
        // 200 trials (a second without rendering): at 40 the 20 µm rate's
        // sampling error (±2–3 %) is as large as its margin over 95 %.
        let n = 200;
        let ok = (0..n)
            .filter(|&i| {
                let mut s = TruthSensor::new(TruthSensorParams {
                    seed: i,
                    ..TruthSensorParams::default()
                });
                let t = sim_trial(d, 100 + i, rig.clone(), &mut s);
                if !t.success {
                    eprintln!("{d} µm seed {}: {:?} {:?}", 100 + i, t.cause, t.error_um);
                }
                t.success
            })
            .count();
        ok as f64 / n as f64
    };
    for d in [96.0, 55.0, 20.0] {
        let r = rate(d, &rig);
        assert!(r >= 0.95, "{d} µm: {r}");
    }
    let harsh = rig.harsher(2.0);
    let (big, small) = (rate(96.0, &harsh), rate(20.0, &harsh));
    assert!(big >= 0.9, "96 µm doubled: {big}");
    assert!(small <= big - 0.1, "20 µm doubled {small} vs 96 µm {big}");
    assert!(small < rate(20.0, &rig) - 0.05);
}

/// Drops the left finger from every observation after `after` sweeps.
struct Blinding<S> {
    inner: S,
    after: usize,
    n: usize,
}

impl<S: Sensor> Sensor for Blinding<S> {
    fn measure(&mut self, sweep: &SweepData) -> allfocus::Result<Observation> {
        let mut o = self.inner.measure(sweep)?;
        self.n += 1;
        if self.n > self.after {
            o.left = None;
        }
        Ok(o)
    }
}

#[test]
fn abort_leaves_the_hand_halted_where_it_was() {
    let rig = RigParams {
        render: false,
        ..RigParams::default()
    };
    let mut r = SimRig::new(55.0, 3, rig).unwrap();
    let mut sensor = Blinding {
        inner: TruthSensor::new(TruthSensorParams::default()),
        after: 30,
        n: 0,
    };
    let mut last_move = 0;
    let report = run_pick(
        &mut r,
        &mut sensor,
        &PickParams::default(),
        600,
        |rec, _| {
            if matches!(rec.command, Command::Move { .. }) {
                last_move = rec.step;
            }
            Ok(())
        },
    )
    .unwrap();
    assert!(matches!(
        report.final_state,
        State::Aborted(AbortReason::TrackingLost(_))
    ));
    assert!(r.is_halted());
    assert!(
        last_move <= 30,
        "moved at step {last_move} after losing the finger"
    );
    // A halted hand refuses motion and the microscope refuses a new sweep range.
    let (l, rt) = (r.left_tip(), r.right_tip());
    assert!(r.move_stage([1.0, 0.0, 0.0]).is_err());
    assert!(r.move_finger([1.0, 0.0, 0.0]).is_err());
    assert!(r.set_sweep(0.0, 40.0).is_err());
    assert_eq!((l, rt), (r.left_tip(), r.right_tip()));
    // Whatever it held, it still holds (nothing was let go by the abort).
    assert!(r.sphere_resting().is_some() || !r.events().is_empty());
}

#[test]
fn bad_parameters_are_errors_not_panics() {
    let p = PickParams {
        max_speed_um_s: 0.0,
        ..PickParams::default()
    };
    assert!(PickController::new(p).is_err());
    assert!(SimRig::new(f64::NAN, 1, RigParams::default()).is_err());
    assert!(SimRig::new(500.0, 1, RigParams::default()).is_err());
    let small = RigParams {
        width: 64,
        height: 64,
        ..RigParams::default()
    };
    assert!(SimRig::new(20.0, 1, small).is_err());
    let mut s = TruthSensor::new(TruthSensorParams::default());
    let sweep = SweepData {
        frames: Vec::new(),
        plane_index: Vec::new(),
        geometry: allfocus::locate::Geometry {
            um_per_px: 0.8,
            swing_um: 80.0,
            planes: 60,
        },
        width: 8,
        height: 8,
        z0_um: 0.0,
        time_s: 0.0,
        truth: None,
    };
    assert!(s.measure(&sweep).is_err());
    assert!(AifSensor::default().measure(&sweep).is_err());
}

fn allfocus(args: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_allfocus"))
        .args(args)
        .output()
        .unwrap()
}

#[test]
fn cli_pick_json_is_one_object_per_size_with_the_contract_fields() {
    let out = allfocus(&[
        "pick",
        "--sim",
        "--truth-sensor",
        "--diameter",
        "20",
        "--trials",
        "4",
        "--seed",
        "7",
        "--json",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).unwrap();
    assert_eq!(text.lines().count(), 1, "{text}");
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(v["diameter_um"], 20.0);
    assert_eq!(v["trials"], 4);
    let s = v["successes"].as_u64().unwrap();
    let failed: u64 = v["failures"]
        .as_object()
        .unwrap()
        .values()
        .map(|c| c.as_u64().unwrap())
        .sum();
    assert_eq!(s + failed, 4);
    assert!((v["success_rate"].as_f64().unwrap() - s as f64 / 4.0).abs() < 1e-12);
    let (mean, max) = (
        v["cycle_s"]["mean"].as_f64().unwrap(),
        v["cycle_s"]["max"].as_f64().unwrap(),
    );
    assert!(mean > 1.0 && max >= mean, "{mean} {max}");
}

#[test]
fn cli_pick_records_overlays_and_an_apng_and_fails_in_one_line() {
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("rec");
    let out = allfocus(&[
        "pick",
        "--sim",
        "--diameter",
        "55",
        "--trials",
        "1",
        "--max-steps",
        "4",
        "--record",
        rec.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let mut names: Vec<String> = std::fs::read_dir(&rec)
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    names.sort();
    assert_eq!(
        names,
        [
            "pick.png",
            "step_0000.png",
            "step_0001.png",
            "step_0002.png",
            "step_0003.png"
        ]
    );
    let apng = std::fs::read(rec.join("pick.png")).unwrap();
    let count = |tag: &[u8]| apng.windows(4).filter(|w| *w == tag).count();
    assert_eq!(count(b"acTL"), 1);
    assert_eq!(count(b"fcTL"), 4);
    let frame = allfocus::io::read_image(rec.join("step_0000.png")).unwrap();
    assert_eq!((frame.width(), frame.height()), (336, 256));
    assert_eq!(frame.format(), allfocus::PixelFormat::Rgb8);

    for bad in [
        &["pick", "--diameter", "20"][..],
        &["pick", "--sim", "--diameter", "500"][..],
        &["pick", "--sim", "--trials", "0"][..],
    ] {
        let out = allfocus(bad);
        assert!(!out.status.success());
        let err = String::from_utf8(out.stderr).unwrap();
        assert_eq!(err.lines().count(), 1, "{err}");
        assert!(err.starts_with("error: "), "{err}");
    }
}

/// The motion gate (control::estimate): beside a sphere a tip read far from
/// where the commanded moves put it is re-read on the predicted row, or
/// predicted for a couple of sweeps; away from spheres LTPM's tip is taken.
#[test]
fn tip_gate_rejects_rim_lengthened_tips_beside_a_sphere_only() {
    use allfocus::control::estimate::{Evidence, GateParams, SphereHint, Taken, TipGate};
    let none = |_: f64| None;
    let mut g = TipGate::new(GateParams::default());
    let sphere = SphereHint {
        center_um: [100.0, 50.0, 20.0],
        diameter_um: 40.0,
    };
    let (l0, r0) = ([77.5, 50.0, 20.0], [122.5, 50.0, 20.0]);
    g.see_sphere(Some(sphere));
    let ((l, tl), (r, tr)) = g.update(
        Evidence {
            raw: Some(l0),
            at_row: &none,
        },
        Evidence {
            raw: Some(r0),
            at_row: &none,
        },
    );
    assert_eq!(
        (l, r, tl, tr),
        (Some(l0), Some(r0), Taken::Measured, Taken::Measured)
    );
    // The stage moves 2 µm in x; the left tip then reads 14 µm up the rim.
    g.commanded(&Command::Move {
        stage_um: [2.0, 0.0, 0.0],
        finger_um: [0.0; 3],
    });
    g.see_sphere(Some(sphere));
    let row = |y: f64| Some([79.5, y, 20.0]);
    let ((l, tl), (r, _)) = g.update(
        Evidence {
            raw: Some([86.0, 36.0, 17.0]),
            at_row: &row,
        },
        Evidence {
            raw: None,
            at_row: &none,
        },
    );
    assert_eq!(tl, Taken::Row);
    assert_eq!(l, Some([79.5, 50.0, 20.0]));
    // The right one, not found, is predicted from the command.
    assert_eq!(r, Some([124.5, 50.0, 20.0]));
    // Far from any sphere the same jump is taken as it comes.
    let mut g = TipGate::new(GateParams::default());
    for raw in [l0, [86.0, 36.0, 17.0]] {
        let ((l, tl), _) = g.update(
            Evidence {
                raw: Some(raw),
                at_row: &none,
            },
            Evidence {
                raw: Some(r0),
                at_row: &none,
            },
        );
        assert_eq!((l, tl), (Some(raw), Taken::Measured));
    }
}
