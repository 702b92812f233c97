//! The pick-and-place sequence of paper B §4.3 as a small, explicit state
//! machine: one [`Observation`] in (one AIF sweep), one [`Command`] out.
//!
//! After the initial setup (paper B Fig. 13a: hand and sphere in the sweep,
//! the hand about 100 µm from the sphere), the states run in this order:
//!
//! | state | does | until |
//! |---|---|---|
//! | [`State::Check`] | checks both tips and the sphere lie inside the sweep and the view | all three seen in range |
//! | [`State::AlignZ`] | moves the right finger (fine module) to the left finger's z (Fig. 13b) | `|Δz| ≤ tol_z` |
//! | [`State::Open`] | opens the gap to D + 5 µm (Step 1) | `|gap − (D+5)| ≤ tol_xy` |
//! | [`State::AdaptSwing`] | optional: narrows SWING to the smallest of {20, …, 100} µm that holds the lift (§5.2) | one command |
//! | [`State::Relatch`] | re-measures the sphere in the new sweep | seen |
//! | [`State::PreGrasp`] | stage: tips' midpoint to the sphere's x, `r + clearance` below it in the image, tips at the sphere's z | within tolerance |
//! | [`State::Advance`] | stage: midpoint onto the sphere's centre, so it lies between the fingers (Fig. 13c) | within tolerance |
//! | [`State::Close`] | fine module: gap to D − 5 µm (Step 2), fed forward past the contact | delivered; gap ≈ D checks the sphere is held (a gap below D − 2.5 µm in two sweeps in a row aborts) |
//! | [`State::Lift`] | stage: up by about one diameter (capped by the sweep's top) (Fig. 13d) | within `tol_z`; a sphere left on the plate aborts |
//! | [`State::Transport`] | stage: 100 µm in x (Step 3, Fig. 13e), z as Lift left it | within `tol_xy` |
//! | [`State::Lower`] | stage: down by the lift (Step 4) | within `tol_z` |
//! | [`State::Release`] | fine module: gap back to D + 5 µm (Fig. 13f) | within `tol_xy` |
//! | [`State::Probe`] | stage: backs away in y by `max(probe_um, r + clearance)`; a sphere that follows by half that is stuck to a finger | done |
//! | [`State::Return`], [`State::PushClose`], [`State::PushDown`], [`State::PushUp`] | push-off (§5.2's remedy): back over the sphere, the right finger closes on it and slides down and up along it, then Release and Probe again | `max_pushes` |
//! | [`State::Retreat`] | stage: tips clear of the sphere | within tolerance |
//! | [`State::Verify`] | measures where the sphere ended up | [`Verdict`] |
//!
//! Every motion step is closed-loop on the latest tips (and, before contact,
//! the sphere), a proportional step clipped to the hand's speed limit
//! (100 µm/s, paper B §5.1) times the AIF period. While the sphere is held
//! (Lift, Transport, Lower) the stage's position is read from the left tip,
//! offset to the grasp's midpoint: the stage carries both fingers and the
//! sphere alike, and the right tip, pressed on the sphere, reads µm off
//! along its axis (so the midpoint would move by its changing error, and
//! the sphere with it). Each state has a timeout;
//! losing a finger (or the sphere where it is needed) for more than
//! `lost_limit` sweeps in a row aborts with the reason, and an abort's one
//! command is [`Command::Halt`]: every axis stops where it is.
//!
//! This module knows nothing of the simulator: it is tested on scripted
//! observations (tests/control.rs) and runs the same on a real rig.

use super::{Observation, SphereObs};

/// Options of the sequence (paper B §4.3's figures as defaults).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PickParams {
    /// Opening beyond the sphere's measured diameter (≈ 5 µm, Step 1).
    pub open_margin_um: f64,
    /// Closing below the diameter (≈ 5 µm, Step 2).
    pub close_margin_um: f64,
    /// The transport (100 µm in x, Step 3).
    pub transport_um: [f64; 3],
    /// The lift; `None`: one diameter (Step 2), capped so that the tips stay
    /// `top_margin_um` below the sweep's top (a 96 µm sphere cannot rise
    /// 96 µm inside an 80 µm SWING).
    pub lift_um: Option<f64>,
    /// Hand speed limit, µm/s (100, paper B §5.1).
    pub max_speed_um_s: f64,
    /// The AIF period, s (FRAME/30 = 1/15 s at FRAME 2, Eq. 3).
    pub period_s: f64,
    /// Position tolerance in the object plane, µm.
    pub tol_xy_um: f64,
    /// z tolerance, µm; `None`: `max(1, 0.75·d + 0.25)` of the sweep.
    pub tol_z_um: Option<f64>,
    /// Gap kept between the tips and the sphere's edge on the way in and out, µm.
    pub clearance_um: f64,
    /// Least distance the hand backs off after a release to see whether the
    /// sphere follows, µm (at least r + clearance is used).
    pub probe_um: f64,
    /// Whether a stuck sphere is pushed off with the other finger (§5.2).
    pub push_off: bool,
    /// Push-off attempts before giving up.
    pub max_pushes: u32,
    /// Sweeps in a row without a needed object before aborting.
    pub lost_limit: u32,
    /// Longest time in one state, s.
    pub state_timeout_s: f64,
    /// How far inside the sweep's z range every object must lie, µm.
    pub edge_margin_um: f64,
    /// Room kept between the lifted tips and the sweep's top, µm: within a
    /// few µm of the sweep's last plane the depth map reads z high (a tip
    /// 4 µm below the top of an 80 µm SWING read 4–11 µm high) and LTPM
    /// loses the finger pressed on the sphere.
    pub top_margin_um: f64,
    /// Placement tolerance of the verification, µm; `None`: `max(4, D/5)`.
    pub place_tol_um: Option<f64>,
    /// Narrow SWING after measuring the sphere (§5.2's proposal).
    pub adaptive_swing: bool,
}

impl Default for PickParams {
    fn default() -> Self {
        PickParams {
            open_margin_um: 5.0,
            close_margin_um: 5.0,
            transport_um: [100.0, 0.0, 0.0],
            lift_um: None,
            max_speed_um_s: 100.0,
            period_s: 2.0 / 30.0,
            tol_xy_um: 1.0,
            tol_z_um: None,
            clearance_um: 6.0,
            probe_um: 8.0,
            push_off: true,
            max_pushes: 3,
            lost_limit: 5,
            state_timeout_s: 8.0,
            edge_margin_um: 2.0,
            top_margin_um: 10.0,
            place_tol_um: None,
            adaptive_swing: false,
        }
    }
}

impl PickParams {
    /// Rejects values the sequence cannot work with.
    pub fn validate(&self) -> crate::Result<()> {
        let pos = |v: f64| v.is_finite() && v > 0.0;
        let nonneg = |v: f64| v.is_finite() && v >= 0.0;
        let ok = nonneg(self.open_margin_um)
            && nonneg(self.close_margin_um)
            && self.transport_um.iter().all(|v| v.is_finite())
            && self.lift_um.is_none_or(nonneg)
            && pos(self.max_speed_um_s)
            && pos(self.period_s)
            && pos(self.tol_xy_um)
            && self.tol_z_um.is_none_or(pos)
            && nonneg(self.clearance_um)
            && pos(self.probe_um)
            && pos(self.state_timeout_s)
            && nonneg(self.edge_margin_um)
            && nonneg(self.top_margin_um)
            && self.place_tol_um.is_none_or(pos);
        if ok {
            Ok(())
        } else {
            Err(crate::Error::InvalidParameter(format!(
                "pick: parameters {self:?} need finite, non-negative margins and positive speed, period and tolerances"
            )))
        }
    }
}

/// Why a sequence stopped before its end.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "cause", content = "detail", rename_all = "kebab-case")]
pub enum AbortReason {
    /// The initial check failed: an object is missing or outside the sweep.
    NotInSweep(String),
    /// A finger or the sphere was not found for `lost_limit` sweeps in a row.
    TrackingLost(String),
    /// A state ran past `state_timeout_s`.
    Timeout(String),
    /// The sphere was not held: the fingers closed past it, or it stayed on
    /// the plate when the hand lifted.
    GraspFailed(String),
    /// The sphere still follows a finger after every push-off.
    Stuck,
    /// The hand or microscope refused a command.
    Device(String),
}

impl AbortReason {
    /// Short name for tables and `failures` counts.
    pub fn cause(&self) -> &'static str {
        match self {
            AbortReason::NotInSweep(_) => "not-in-sweep",
            AbortReason::TrackingLost(_) => "tracking-lost",
            AbortReason::Timeout(_) => "timeout",
            AbortReason::GraspFailed(_) => "grasp-failed",
            AbortReason::Stuck => "stuck",
            AbortReason::Device(_) => "device",
        }
    }
}

impl std::fmt::Display for AbortReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            AbortReason::NotInSweep(s) => write!(f, "not in the sweep: {s}"),
            AbortReason::TrackingLost(s) => write!(f, "tracking lost: {s}"),
            AbortReason::Timeout(s) => write!(f, "timeout in {s}"),
            AbortReason::GraspFailed(s) => write!(f, "grasp failed: {s}"),
            AbortReason::Stuck => write!(f, "sphere stuck to a finger after every push-off"),
            AbortReason::Device(s) => write!(f, "device: {s}"),
        }
    }
}

/// The controller's own verdict at the end of a cycle.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Verdict {
    /// The sphere lies within the placement tolerance of its target.
    Placed { error_um: f64 },
    /// It lies elsewhere (it slipped, or was dragged).
    Misplaced { error_um: f64 },
}

/// The states, in sequence order (see the module docs).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum State {
    Check,
    AlignZ,
    Open,
    AdaptSwing,
    Relatch,
    PreGrasp,
    Advance,
    Close,
    Lift,
    Transport,
    Lower,
    Release,
    Probe,
    Return,
    PushClose,
    PushDown,
    PushUp,
    Retreat,
    Verify,
    Done(Verdict),
    Aborted(AbortReason),
}

impl State {
    /// The state's name, as in the overlays and logs.
    pub fn name(&self) -> &'static str {
        match self {
            State::Check => "check",
            State::AlignZ => "align-z",
            State::Open => "open",
            State::AdaptSwing => "adapt-swing",
            State::Relatch => "relatch",
            State::PreGrasp => "pre-grasp",
            State::Advance => "advance",
            State::Close => "close",
            State::Lift => "lift",
            State::Transport => "transport",
            State::Lower => "lower",
            State::Release => "release",
            State::Probe => "probe",
            State::Return => "return",
            State::PushClose => "push-close",
            State::PushDown => "push-down",
            State::PushUp => "push-up",
            State::Retreat => "retreat",
            State::Verify => "verify",
            State::Done(_) => "done",
            State::Aborted(_) => "aborted",
        }
    }

    pub fn is_terminal(&self) -> bool {
        matches!(self, State::Done(_) | State::Aborted(_))
    }
}

/// What the controller asks of the rig after one sweep.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Command {
    /// Nothing moves this period.
    Hold,
    /// Relative moves of the stage (both fingers) and of the right finger's
    /// tip (fine module), µm, each within `max_speed · period`.
    Move {
        stage_um: [f64; 3],
        finger_um: [f64; 3],
    },
    /// A new sweep: plane 0 at world `z0_um`, over `swing_um` (§5.2).
    SetSweep { z0_um: f64, swing_um: f64 },
    /// Stop every axis (abort).
    Halt,
}

/// What the sequence has measured and fixed so far.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Plan {
    /// The sphere's measured diameter, µm (mean of the sweeps before contact).
    pub diameter_um: f64,
    /// Its measured centre, µm (mean over the sweeps before contact).
    pub sphere_um: [f64; 3],
    /// Sweeps averaged into `sphere_um` and `diameter_um`.
    pub samples: u32,
    /// Tips' midpoint once the grasp closed (the reference of lift,
    /// transport and lower).
    pub grasp_mid_um: [f64; 3],
    /// The lift actually used, µm.
    pub lift_um: f64,
    /// Where the sphere should end: its centre plus the transport.
    pub target_um: [f64; 3],
}

/// The pick-and-place state machine.
#[derive(Debug, Clone)]
pub struct PickController {
    params: PickParams,
    state: State,
    entered_s: Option<f64>,
    lost: u32,
    plan: Plan,
    /// Motion still to feed forward in the current state (Close, push strokes).
    pending_finger: [f64; 3],
    /// Goal of the current stage motion (tips' midpoint; z: the tips' mean).
    goal: Option<[f64; 3]>,
    pushes: u32,
    /// Depth of the current push stroke, µm.
    push_um: f64,
    /// Midpoint of the tips at the release.
    release_mid: [f64; 3],
    /// The left tip when the grasp closed: while the sphere is held, the
    /// stage's position is read from the left finger (on the stage only,
    /// not the one pressed on the sphere), offset to the grasp's midpoint.
    grasp_left: [f64; 3],
    /// Sweeps in a row whose measured gap says the close went past the
    /// sphere (two abort: one sweep's tips may be off).
    doubts: u32,
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn add(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

fn norm(a: [f64; 3]) -> f64 {
    (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt()
}

fn dist_xy(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

impl PickController {
    pub fn new(params: PickParams) -> crate::Result<Self> {
        params.validate()?;
        Ok(PickController {
            params,
            state: State::Check,
            entered_s: None,
            lost: 0,
            plan: Plan::default(),
            pending_finger: [0.0; 3],
            goal: None,
            pushes: 0,
            push_um: 0.0,
            release_mid: [0.0; 3],
            doubts: 0,
            grasp_left: [0.0; 3],
        })
    }

    pub fn state(&self) -> &State {
        &self.state
    }

    pub fn plan(&self) -> &Plan {
        &self.plan
    }

    pub fn params(&self) -> &PickParams {
        &self.params
    }

    /// Push-off attempts made so far.
    pub fn pushes(&self) -> u32 {
        self.pushes
    }

    /// Longest move of one period, µm.
    pub fn max_step_um(&self) -> f64 {
        self.params.max_speed_um_s * self.params.period_s
    }

    /// Ends the sequence from outside (a device error): the next command is
    /// [`Command::Halt`].
    pub fn abort(&mut self, reason: AbortReason) -> Command {
        self.state = State::Aborted(reason);
        Command::Halt
    }

    fn go(&mut self, s: State) {
        self.state = s;
        self.entered_s = None;
        self.goal = None;
        self.lost = 0;
        self.doubts = 0;
    }

    fn clip(&self, v: [f64; 3]) -> [f64; 3] {
        let n = norm(v);
        let m = self.max_step_um();
        if n > m {
            let k = m / n;
            [v[0] * k, v[1] * k, v[2] * k]
        } else {
            v
        }
    }

    /// How far the hand backs off after a release: `probe_um`, or clear of
    /// the sphere (r + clearance) if that is farther, so that a sphere that
    /// follows moves by much more than the sphere search's error beside the
    /// glass.
    fn probe_um(&self) -> f64 {
        self.params
            .probe_um
            .max(self.plan.diameter_um / 2.0 + self.params.clearance_um)
    }

    fn tol_z(&self, obs: &Observation) -> f64 {
        self.params
            .tol_z_um
            .unwrap_or_else(|| (0.75 * obs.plane_um + 0.25).max(1.0))
    }

    fn stage(&self, v: [f64; 3]) -> Command {
        Command::Move {
            stage_um: self.clip(v),
            finger_um: [0.0; 3],
        }
    }

    fn finger(&self, v: [f64; 3]) -> Command {
        Command::Move {
            stage_um: [0.0; 3],
            finger_um: self.clip(v),
        }
    }

    /// Feeds `pending_finger` forward one clipped step; `None` when delivered.
    fn feed_finger(&mut self) -> Option<Command> {
        if norm(self.pending_finger) < 1e-9 {
            return None;
        }
        let step = self.clip(self.pending_finger);
        self.pending_finger = sub(self.pending_finger, step);
        Some(Command::Move {
            stage_um: [0.0; 3],
            finger_um: step,
        })
    }

    /// The grasp's midpoint while the sphere is held, read from the left tip
    /// (the stage moves both fingers and the held sphere alike; the right
    /// tip, pressed on the sphere, reads µm off along its axis).
    fn held_mid(&self, left: [f64; 3]) -> [f64; 3] {
        add(left, sub(self.plan.grasp_mid_um, self.grasp_left))
    }

    /// Stage step toward `goal` (midpoint xy, tips' mean z); `None` when
    /// within tolerance.
    fn toward(&self, goal: [f64; 3], here: [f64; 3], obs: &Observation) -> Option<Command> {
        let e = sub(goal, here);
        let xy = (e[0] * e[0] + e[1] * e[1]).sqrt();
        if xy <= self.params.tol_xy_um && e[2].abs() <= self.tol_z(obs) {
            None
        } else {
            Some(self.stage(e))
        }
    }

    /// The target sphere in `obs`: before anything is latched the most
    /// confident one, after that the one nearest the latched centre (within
    /// a diameter and a half).
    fn find_sphere(&self, obs: &Observation, near: Option<[f64; 3]>) -> Option<SphereObs> {
        match near {
            None => obs.spheres.first().copied(),
            Some(c) => obs
                .spheres
                .iter()
                .filter(|s| dist_xy(s.center_um, c) <= 1.5 * self.plan.diameter_um.max(10.0))
                .min_by(|a, b| dist_xy(a.center_um, c).total_cmp(&dist_xy(b.center_um, c)))
                .copied(),
        }
    }

    /// Folds a measurement of the resting sphere into the plan's mean.
    fn accumulate(&mut self, s: &SphereObs) {
        let n = self.plan.samples as f64;
        let k = 1.0 / (n + 1.0);
        for i in 0..3 {
            self.plan.sphere_um[i] += (s.center_um[i] - self.plan.sphere_um[i]) * k;
        }
        self.plan.diameter_um += (s.diameter_um - self.plan.diameter_um) * k;
        self.plan.samples += 1;
    }

    fn sphere_lost(&mut self) -> Command {
        self.lost += 1;
        if self.lost > self.params.lost_limit {
            let what = format!(
                "sphere not found in {} sweeps ({})",
                self.lost,
                self.state.name()
            );
            self.abort(AbortReason::TrackingLost(what))
        } else {
            Command::Hold
        }
    }

    /// One step: the command for the sweep `obs`.
    pub fn step(&mut self, obs: &Observation) -> Command {
        if self.state.is_terminal() {
            return match self.state {
                State::Aborted(_) => Command::Halt,
                _ => Command::Hold,
            };
        }
        let t0 = *self.entered_s.get_or_insert(obs.time_s);
        if obs.time_s - t0 > self.params.state_timeout_s {
            let name = self.state.name().to_string();
            return self.abort(AbortReason::Timeout(name));
        }
        let (left, right) = match (obs.left, obs.right) {
            (Some(l), Some(r)) => (l, r),
            (l, _) => {
                self.lost += 1;
                if self.lost > self.params.lost_limit {
                    let which = if l.is_none() { "left" } else { "right" };
                    let what = format!(
                        "{which} finger not found in {} sweeps ({})",
                        self.lost,
                        self.state.name()
                    );
                    return self.abort(AbortReason::TrackingLost(what));
                }
                return Command::Hold;
            }
        };
        let mid = [
            (left[0] + right[0]) / 2.0,
            (left[1] + right[1]) / 2.0,
            (left[2] + right[2]) / 2.0,
        ];
        let gap = right[0] - left[0];
        let d = self.plan.diameter_um;
        let r = d / 2.0;
        let p = self.params.clone();
        match self.state.clone() {
            State::Check => {
                let Some(s) = self.find_sphere(obs, None) else {
                    return self.sphere_lost();
                };
                let [lo, hi] = obs.sweep_z_um;
                let m = p.edge_margin_um;
                let out: Vec<String> = [
                    ("left finger", left),
                    ("right finger", right),
                    ("sphere", s.center_um),
                ]
                .iter()
                .filter(|(_, q)| {
                    q[2] < lo + m
                        || q[2] > hi - m
                        || q[0] < 0.0
                        || q[1] < 0.0
                        || q[0] > obs.fov_um[0]
                        || q[1] > obs.fov_um[1]
                })
                .map(|(n, q)| format!("{n} at z {:.1} µm (sweep {lo:.1}..{hi:.1})", q[2]))
                .collect();
                if !out.is_empty() {
                    self.lost += 1;
                    if self.lost > p.lost_limit {
                        return self.abort(AbortReason::NotInSweep(out.join(", ")));
                    }
                    return Command::Hold;
                }
                self.plan = Plan::default();
                self.accumulate(&s);
                self.go(State::AlignZ);
                Command::Hold
            }
            State::AlignZ => {
                if let Some(s) = self.find_sphere(obs, Some(self.plan.sphere_um)) {
                    self.accumulate(&s);
                }
                let dz = left[2] - right[2];
                if dz.abs() <= self.tol_z(obs) {
                    self.go(State::Open);
                    return Command::Hold;
                }
                self.finger([0.0, 0.0, dz])
            }
            State::Open => {
                if let Some(s) = self.find_sphere(obs, Some(self.plan.sphere_um)) {
                    self.accumulate(&s);
                }
                let e = self.plan.diameter_um + p.open_margin_um - gap;
                if e.abs() <= p.tol_xy_um {
                    let next = if p.adaptive_swing {
                        State::AdaptSwing
                    } else {
                        State::PreGrasp
                    };
                    self.go(next);
                    return Command::Hold;
                }
                self.finger([e, 0.0, 0.0])
            }
            State::AdaptSwing => {
                let lift = p.lift_um.unwrap_or(d);
                let z_low = self.plan.sphere_um[2].min(mid[2]);
                // Room below the tips for a push-off stroke, margins at both
                // ends, the lift above.
                let push = (r / 2.0).min(5.0) + 1.0;
                let need = lift + 2.0 * p.edge_margin_um + p.top_margin_um + push;
                let swing = [20.0, 40.0, 60.0, 80.0, 100.0]
                    .into_iter()
                    .find(|&s| s >= need)
                    .unwrap_or(100.0);
                let (lo, hi) = (obs.sweep_z_um[0], obs.sweep_z_um[1]);
                self.go(State::Relatch);
                if swing + 1e-9 >= hi - lo + obs.plane_um {
                    return Command::Hold; // no narrower sweep holds it
                }
                Command::SetSweep {
                    z0_um: z_low - 2.0 * p.edge_margin_um - push,
                    swing_um: swing,
                }
            }
            State::Relatch => {
                let Some(s) = self.find_sphere(obs, Some(self.plan.sphere_um)) else {
                    return self.sphere_lost();
                };
                // Finer planes now: start the mean afresh.
                self.plan.samples = 0;
                self.accumulate(&s);
                let e = self.plan.diameter_um + p.open_margin_um - gap;
                if e.abs() > p.tol_xy_um {
                    return self.finger([e, 0.0, 0.0]);
                }
                self.go(State::PreGrasp);
                Command::Hold
            }
            State::PreGrasp => {
                if let Some(s) = self.find_sphere(obs, Some(self.plan.sphere_um)) {
                    if dist_xy(s.center_um, mid) > r + p.clearance_um / 2.0 {
                        self.accumulate(&s);
                    }
                }
                let c = self.plan.sphere_um;
                let goal = [c[0], c[1] + r + p.clearance_um, c[2]];
                match self.toward(goal, mid, obs) {
                    Some(cmd) => cmd,
                    None => {
                        self.go(State::Advance);
                        Command::Hold
                    }
                }
            }
            State::Advance => {
                let goal = self.plan.sphere_um;
                match self.toward(goal, mid, obs) {
                    Some(cmd) => cmd,
                    None => {
                        self.plan.grasp_mid_um = mid;
                        // Fed forward: the sphere stops the glass at gap ≈ D.
                        self.pending_finger = [d - p.close_margin_um - gap, 0.0, 0.0];
                        self.go(State::Close);
                        Command::Hold
                    }
                }
            }
            State::Close => {
                if let Some(cmd) = self.feed_finger() {
                    return cmd;
                }
                if gap < d - p.close_margin_um / 2.0 {
                    // One more sweep's evidence before deciding.
                    self.doubts += 1;
                    if self.doubts < 2 {
                        return Command::Hold;
                    }
                    return self.abort(AbortReason::GraspFailed(format!(
                        "the fingers closed to {gap:.1} µm, past the {d:.1} µm sphere"
                    )));
                }
                // The reference of the held moves, as the tips now stand.
                self.plan.grasp_mid_um = mid;
                self.grasp_left = left;
                let room = obs.sweep_z_um[1] - p.top_margin_um - mid[2];
                self.plan.lift_um = p.lift_um.unwrap_or(d).min(room).max(0.0);
                self.goal = Some(add(self.plan.grasp_mid_um, [0.0, 0.0, self.plan.lift_um]));
                let goal = self.goal;
                self.go(State::Lift);
                self.goal = goal;
                Command::Hold
            }
            State::Lift => {
                let here = self.held_mid(left);
                let goal = self.goal.unwrap_or(self.plan.grasp_mid_um);
                if let Some(cmd) = self.toward([here[0], here[1], goal[2]], here, obs) {
                    return cmd;
                }
                // Did the sphere come along? A sphere still on the plate where
                // it was means the grasp did not hold.
                let c = self.plan.sphere_um;
                if let Some(s) = self.find_sphere(obs, Some(c)) {
                    let stayed = dist_xy(s.center_um, c) < r / 2.0
                        && (s.center_um[2] - c[2]).abs() < self.plan.lift_um / 2.0
                        && self.plan.lift_um > 2.0 * self.tol_z(obs);
                    if stayed {
                        return self.abort(AbortReason::GraspFailed(
                            "the sphere stayed on the plate when the hand lifted".into(),
                        ));
                    }
                }
                self.plan.target_um = add(self.plan.sphere_um, p.transport_um);
                let goal = add(self.plan.grasp_mid_um, p.transport_um);
                self.go(State::Transport);
                self.goal = Some(add(goal, [0.0, 0.0, self.plan.lift_um]));
                Command::Hold
            }
            State::Transport => {
                let here = self.held_mid(left);
                let mut goal = self.goal.unwrap_or(here);
                if p.transport_um[2] == 0.0 {
                    // The stage keeps the z Lift reached: near the sweep's
                    // top the tips' z reads µm off from sweep to sweep, and
                    // chasing it only shakes the held sphere.
                    goal[2] = here[2];
                }
                match self.toward(goal, here, obs) {
                    Some(cmd) => cmd,
                    None => {
                        let g = add(self.plan.grasp_mid_um, p.transport_um);
                        self.go(State::Lower);
                        self.goal = Some(g);
                        Command::Hold
                    }
                }
            }
            State::Lower => {
                let here = self.held_mid(left);
                let goal = self.goal.unwrap_or(here);
                match self.toward(goal, here, obs) {
                    Some(cmd) => cmd,
                    None => {
                        self.go(State::Release);
                        Command::Hold
                    }
                }
            }
            State::Release => {
                let e = d + p.open_margin_um - gap;
                if e.abs() <= p.tol_xy_um {
                    self.release_mid = mid;
                    self.go(State::Probe);
                    self.goal = Some(add(mid, [0.0, self.probe_um(), 0.0]));
                    return Command::Hold;
                }
                self.finger([e, 0.0, 0.0])
            }
            State::Probe => {
                let goal = self.goal.unwrap_or(mid);
                if let Some(cmd) = self.toward(goal, mid, obs) {
                    return cmd;
                }
                let Some(s) = self.find_sphere(obs, Some(self.plan.target_um)) else {
                    return self.sphere_lost();
                };
                let followed = s.center_um[1] - self.release_mid[1] > self.probe_um() / 2.0;
                if !followed {
                    let g = [mid[0], self.plan.target_um[1] + r + p.clearance_um, mid[2]];
                    self.go(State::Retreat);
                    self.goal = Some(g);
                    return Command::Hold;
                }
                if !p.push_off || self.pushes >= p.max_pushes {
                    return self.abort(AbortReason::Stuck);
                }
                self.pushes += 1;
                let g = self.release_mid;
                self.go(State::Return);
                self.goal = Some(g);
                Command::Hold
            }
            State::Return => {
                let goal = self.goal.unwrap_or(mid);
                match self.toward(goal, mid, obs) {
                    Some(cmd) => cmd,
                    None => {
                        // Close onto the stuck sphere (the glass stops at D).
                        // To 1 µm short of contact: touching, not squeezing.
                        self.pending_finger = [d + 1.0 - gap, 0.0, 0.0];
                        self.go(State::PushClose);
                        Command::Hold
                    }
                }
            }
            State::PushClose => {
                if let Some(cmd) = self.feed_finger() {
                    return cmd;
                }
                // A stroke of min(r/2, 5) µm and a bit, within the sweep.
                let room = right[2] - obs.sweep_z_um[0] - p.edge_margin_um;
                self.push_um = ((r / 2.0).min(5.0) + 1.0).min(room).max(0.0);
                self.pending_finger = [0.0, 0.0, -self.push_um];
                self.go(State::PushDown);
                Command::Hold
            }
            State::PushDown => {
                if let Some(cmd) = self.feed_finger() {
                    return cmd;
                }
                self.pending_finger = [0.0, 0.0, self.push_um];
                self.go(State::PushUp);
                Command::Hold
            }
            State::PushUp => {
                if let Some(cmd) = self.feed_finger() {
                    return cmd;
                }
                self.go(State::Release);
                Command::Hold
            }
            State::Retreat => {
                let goal = self.goal.unwrap_or(mid);
                match self.toward(goal, mid, obs) {
                    Some(cmd) => cmd,
                    None => {
                        self.go(State::Verify);
                        Command::Hold
                    }
                }
            }
            State::Verify => {
                // The sphere nearest the target, however far (it may have
                // slipped on the way).
                let t = self.plan.target_um;
                let Some(s) = obs
                    .spheres
                    .iter()
                    .min_by(|a, b| dist_xy(a.center_um, t).total_cmp(&dist_xy(b.center_um, t)))
                    .copied()
                else {
                    return self.sphere_lost();
                };
                let error = norm(sub(s.center_um, t));
                let tol = p.place_tol_um.unwrap_or((d / 5.0).max(4.0));
                self.state = State::Done(if error <= tol {
                    Verdict::Placed { error_um: error }
                } else {
                    Verdict::Misplaced { error_um: error }
                });
                Command::Hold
            }
            State::Done(_) | State::Aborted(_) => Command::Hold,
        }
    }
}
