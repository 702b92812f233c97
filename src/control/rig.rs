//! The simulated pick rig: paper B §2.2's two-fingered hand and §4.3's
//! microsphere on a glass plate, under the simulated microscope.
//!
//! **Hand.** The left finger is fixed on the motorised stage; the right
//! finger rides on the stage too, on a fine 3-DOF module. "After the initial
//! setup" (the Jacobian calibration of paper A) the fine module takes tip
//! displacements in µm and delivers them with a per-trial scale error drawn
//! from `±finger_scale_error` plus `finger_noise_um` RMS per move; the stage
//! delivers with `±stage_scale_error` and `stage_noise_um` RMS.
//!
//! **Scene.** Each trial lays out the fingers (shapes from
//! [`crate::sim::layout`]'s microhand scene: tips up, leaning toward each
//! other, inclined to the plate), about 100 µm to the right of a sphere of
//! the asked diameter resting on the plate, all inside the sweep (paper B
//! Fig. 13a). Every sweep is rendered with [`crate::sim::render_model`]
//! with the objects where the physics below puts them; objects are static
//! within a sweep (a simplification: at the 100 µm/s limit the hand moves
//! at most 6.7 µm in a 1/15 s sweep, and it moves between sweeps here).
//!
//! **Contact physics** (a documented model, not a simulation of forces):
//! - *Blocking.* A sphere between the tips (its centre between them in x,
//!   within 0.6·r of their midpoint in y and 0.9·r of their z) stops the
//!   right glass at a gap equal to the diameter D; the fine module's
//!   commanded gap below D is the squeeze.
//! - *Grasp.* It forms when the squeeze exceeds 0.5 µm with the sphere
//!   between the tips. Its contact quality is `1 − Δz/(grasp_z_frac·r)`,
//!   Δz the larger distance of a tip's z from the sphere's centre: a finger
//!   above or below the equator holds worse, and a sphere of small r
//!   tolerates less z error (the AIF's z resolution d, paper B §5.2). At
//!   zero quality the sphere squeezes out (`missed-grasp`).
//! - *Slip.* The grip margin is `grip_um · quality · min(1, squeeze/5 µm)`.
//!   At every onset of a stage motion while held (start, or a change of
//!   direction), the hand vibrates with an amplitude `vibration_um·|g|`,
//!   g standard normal (the piezo sweep's vibration, §5.2); above the
//!   margin the sphere slides out and falls to the plate (`slipped`).
//! - *Adhesion.* On opening, a sphere sticks to one finger (either, at
//!   random) with probability `A = min(1, adhesion·20/D)` (smaller spheres
//!   are more adhesive, §5.2; `adhesion` is the stick probability of a
//!   20 µm sphere) and then follows that finger's tip.
//! - *Push-off* (§5.2's remedy). While a sphere is stuck and the right tip
//!   touches it (gap ≤ D + 2.5 µm), a downward stroke of the right finger of
//!   [`push_stroke_um`] (r/2, at most 5 µm) frees it with probability `1 − A`; it falls to the plate where it
//!   is.
//! - *Vibration* also jitters every frame's focal plane by `vibration_um`
//!   RMS ([`SimConfig::vibration_um`]), which degrades the HEIGHT map.

use super::{Hand, Microscope, SphereObs, SweepData, SweepTruth};
use crate::error::{Error, Result};
use crate::locate::Geometry;
use crate::sim::rng::{hash, Rng};
use crate::sim::scene::{Glass, Object, SceneModel, Sphere};
use crate::sim::{self, Scene, SimConfig};

/// The rig's documented parameters.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RigParams {
    /// Frame size, px (0.8 µm/px with the default optics: 336×256 px is a
    /// 269×205 µm field, enough for a 96 µm sphere, its 100 µm transport and
    /// the fingers beside it).
    pub width: u32,
    pub height: u32,
    /// SWING at the start, µm (80, paper B §5.2).
    pub swing_um: f64,
    /// FRAME (2: 60 planes, 15 AIF/s, paper B Eq. 2–3).
    pub frame: u32,
    /// RMS vibration from the piezo sweep, µm: focal jitter of every frame
    /// and the hand's vibration at motion onsets.
    pub vibration_um: f64,
    /// Stick probability of a 20 µm sphere on release (scales with 1/D).
    pub adhesion: f64,
    /// Vibration amplitude a centred, fully squeezed grasp withstands, µm.
    pub grip_um: f64,
    /// A tip farther than this fraction of r from the sphere's centre z
    /// holds nothing.
    pub grasp_z_frac: f64,
    /// Fine module: bound of the per-trial scale error (fraction) and RMS
    /// noise per move, µm.
    pub finger_scale_error: f64,
    pub finger_noise_um: f64,
    /// Stage: bound of the per-trial scale error and RMS noise per move, µm.
    pub stage_scale_error: f64,
    pub stage_noise_um: f64,
    /// Camera shot and read noise.
    pub camera_noise: bool,
    /// Depth slice spacing of the renderer, µm ([`SimConfig::slice_um`];
    /// `None`: the simulator's converged default, `max(d/2, DOF/16)`).
    pub slice_um: Option<f64>,
    /// Render the frames (off: only [`super::TruthSensor`] can measure).
    pub render: bool,
}

impl Default for RigParams {
    fn default() -> Self {
        RigParams {
            width: 336,
            height: 256,
            swing_um: 80.0,
            frame: 2,
            vibration_um: 0.3,
            adhesion: 0.3,
            grip_um: 2.0,
            grasp_z_frac: 0.5,
            finger_scale_error: 0.02,
            finger_noise_um: 0.1,
            stage_scale_error: 0.01,
            stage_noise_um: 0.2,
            camera_noise: true,
            slice_um: None,
            render: true,
        }
    }
}

impl RigParams {
    /// The same rig with vibration and adhesion scaled by `k` (the "doubled"
    /// table of docs/accuracy.md).
    pub fn harsher(&self, k: f64) -> Self {
        RigParams {
            vibration_um: self.vibration_um * k,
            adhesion: self.adhesion * k,
            ..self.clone()
        }
    }

    pub fn validate(&self) -> Result<()> {
        let f = |v: f64| v.is_finite() && v >= 0.0;
        let ok = f(self.vibration_um)
            && f(self.adhesion)
            && f(self.grip_um)
            && self.grasp_z_frac.is_finite()
            && self.grasp_z_frac > 0.0
            && f(self.finger_scale_error)
            && f(self.finger_noise_um)
            && f(self.stage_scale_error)
            && f(self.stage_noise_um);
        if !ok {
            return Err(Error::InvalidParameter(format!(
                "rig: parameters {self:?} must be finite and non-negative"
            )));
        }
        self.sim_config(0, self.swing_um).validate()
    }

    fn sim_config(&self, seed: u64, swing_um: f64) -> SimConfig {
        SimConfig {
            scene: Scene::Microhand,
            seed,
            width: self.width,
            height: self.height,
            swing_um,
            frame: self.frame,
            noise: self.camera_noise,
            vibration_um: self.vibration_um,
            slice_um: self.slice_um,
            ..SimConfig::default()
        }
    }
}

/// Which finger.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Side {
    Left,
    Right,
}

/// What happened to the sphere, as the physics saw it.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "event", rename_all = "kebab-case")]
pub enum RigEvent {
    Grasped { quality: f64, margin_um: f64 },
    MissedGrasp,
    Slipped { amplitude_um: f64, margin_um: f64 },
    Released,
    Stuck { side: Side },
    PushedOff,
    PushFailed,
}

impl RigEvent {
    /// The failure cause this event stands for, if it is one.
    pub fn cause(&self) -> Option<&'static str> {
        match self {
            RigEvent::MissedGrasp => Some("missed-grasp"),
            RigEvent::Slipped { .. } => Some("slipped"),
            _ => None,
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
enum Hold {
    OnPlate,
    Grasped { offset: [f64; 3], quality: f64 },
    Stuck { side: Side, offset: [f64; 3] },
}

/// The simulated rig: hand, sphere and microscope (see the module docs).
#[derive(Debug, Clone)]
pub struct SimRig {
    params: RigParams,
    seed: u64,
    rng: Rng,
    model: SceneModel,
    /// Glass shapes of the two fingers (their `tip_um` is set per sweep).
    glass: [Glass; 2],
    left0: [f64; 3],
    right0: [f64; 3],
    stage: [f64; 3],
    finger: [f64; 3],
    finger_scale: f64,
    stage_scale: f64,
    sphere: [f64; 3],
    radius: f64,
    plate_z: f64,
    hold: Hold,
    push_acc: f64,
    last_stage_dir: Option<[f64; 3]>,
    z0: f64,
    swing: f64,
    sweeps: u64,
    time_s: f64,
    halted: bool,
    events: Vec<(f64, RigEvent)>,
    initial_sphere: [f64; 3],
}

fn add(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

/// Field kept between a tip and the image's side edge at the grasp, µm:
/// LTPM needs the glass near the tip (its 80 px fit) inside the image.
pub const FINGER_ROOM_UM: f64 = 25.0;

/// The downward stroke of the right finger along a stuck sphere that frees
/// it (with probability `1 − A`): half its radius, at most 5 µm.
pub fn push_stroke_um(radius_um: f64) -> f64 {
    (radius_um / 2.0).min(5.0)
}

impl SimRig {
    /// A trial's rig: a sphere of `diameter_um`, laid out from `seed`.
    pub fn new(diameter_um: f64, seed: u64, params: RigParams) -> Result<Self> {
        params.validate()?;
        if !(diameter_um.is_finite() && (5.0..=120.0).contains(&diameter_um)) {
            return Err(Error::InvalidParameter(format!(
                "rig: sphere diameter {diameter_um} µm is outside 5..=120"
            )));
        }
        let cfg = params.sim_config(seed, params.swing_um);
        let upp = cfg.optics.um_per_px();
        let (wu, hu) = (params.width as f64 * upp, params.height as f64 * upp);
        let r = diameter_um / 2.0;
        let transport = 100.0;
        let need_w = 2.0 * r + transport + 5.0 + 2.0 * FINGER_ROOM_UM;
        let need_h = 2.0 * r + 100.0;
        if wu < need_w || hu < need_h {
            return Err(Error::InvalidParameter(format!(
                "rig: a {wu:.0}×{hu:.0} µm field cannot hold a {diameter_um} µm sphere, its {transport} µm transport and the fingers (needs {need_w:.0}×{need_h:.0} µm)"
            )));
        }
        let mut model = sim::layout(&cfg);
        let mut glass = Vec::new();
        model.objects.retain(|o| match o {
            Object::Glass(g) => {
                glass.push(g.clone());
                false
            }
            _ => false,
        });
        let find = |name: &str| glass.iter().find(|g| g.name == name).cloned();
        let (Some(gl), Some(gr)) = (find("left"), find("right")) else {
            return Err(Error::InvalidParameter(
                "rig: the microhand layout has no left and right finger".into(),
            ));
        };
        let mut rng = Rng::stream(seed, &[0x9_1C4, diameter_um.to_bits()]);
        let z_top = cfg.z_top_um();
        // Room on the left for the left finger (its tip and the leaning
        // glass LTPM fits) when the sphere lies between the fingers.
        let x0 = r + 2.5 + FINGER_ROOM_UM + rng.range(0.0, 4.0);
        let y0 = (r + 4.0).max(0.2 * hu) + rng.range(0.0, 5.0);
        let zc = rng.range(0.2, 0.3) * z_top;
        let sphere = [x0, y0, zc];
        // The hand about 100 µm beside the sphere, tips below it in the image.
        let gap0 = rng.range(diameter_um * 0.4, diameter_um * 0.8).max(12.0);
        // The left tip as far from the sphere as the field allows, with room
        // for the right finger to open to D + 5 µm and more.
        let lx = (x0 + r + 60.0 + rng.range(0.0, 20.0)).min(wu - diameter_um - 25.0);
        let cx = lx + gap0 / 2.0;
        let ty = y0 + r + 14.0 + rng.range(0.0, 10.0);
        let zl = zc + rng.range(-3.0, 3.0);
        let zr = zl + rng.range(-6.0, 6.0);
        let left0 = [cx - gap0 / 2.0, ty, zl];
        let right0 = [cx + gap0 / 2.0, ty + rng.range(-3.0, 3.0), zr];
        let finger_scale = 1.0 + rng.range(-1.0, 1.0) * params.finger_scale_error;
        let stage_scale = 1.0 + rng.range(-1.0, 1.0) * params.stage_scale_error;
        let swing = params.swing_um;
        Ok(SimRig {
            rng,
            seed,
            model,
            glass: [gl, gr],
            left0,
            right0,
            stage: [0.0; 3],
            finger: [0.0; 3],
            finger_scale,
            stage_scale,
            sphere,
            radius: r,
            plate_z: zc - r,
            hold: Hold::OnPlate,
            push_acc: 0.0,
            last_stage_dir: None,
            z0: 0.0,
            swing,
            sweeps: 0,
            time_s: 0.0,
            halted: false,
            events: Vec::new(),
            initial_sphere: sphere,
            params,
        })
    }

    pub fn params(&self) -> &RigParams {
        &self.params
    }

    pub fn diameter_um(&self) -> f64 {
        2.0 * self.radius
    }

    /// The left tip, world µm.
    pub fn left_tip(&self) -> [f64; 3] {
        add(self.left0, self.stage)
    }

    /// Where the right tip would be without the sphere in the way.
    fn right_free(&self) -> [f64; 3] {
        add(add(self.right0, self.stage), self.finger)
    }

    /// The right tip, world µm (stopped at the sphere's diameter).
    pub fn right_tip(&self) -> [f64; 3] {
        let mut r = self.right_free();
        if self.blocks() {
            r[0] = r[0].max(self.left_tip()[0] + self.diameter_um());
        }
        r
    }

    /// The sphere's centre, world µm.
    pub fn sphere_center(&self) -> [f64; 3] {
        self.sphere
    }

    /// The sphere's centre when it rests free on the plate.
    pub fn sphere_resting(&self) -> Option<[f64; 3]> {
        (self.hold == Hold::OnPlate).then_some(self.sphere)
    }

    /// Whether a finger holds the sphere by adhesion.
    pub fn sphere_stuck(&self) -> bool {
        matches!(self.hold, Hold::Stuck { .. })
    }

    /// The sphere's centre at the start of the trial.
    pub fn initial_sphere(&self) -> [f64; 3] {
        self.initial_sphere
    }

    /// What the physics did, with the rig time of each event.
    pub fn events(&self) -> &[(f64, RigEvent)] {
        &self.events
    }

    /// The commanded gap between the tips minus the diameter (negative:
    /// squeezing).
    fn squeeze(&self) -> f64 {
        self.diameter_um() - (self.right_free()[0] - self.left_tip()[0])
    }

    /// Whether the sphere sits between the tips (module docs, "Blocking").
    fn blocks(&self) -> bool {
        let (l, rf) = (self.left_tip(), self.right_free());
        let c = self.sphere;
        let r = self.radius;
        let my = (l[1] + rf[1]) / 2.0;
        let mz = (l[2] + rf[2]) / 2.0;
        c[0] > l[0]
            && c[0] < l[0] + 2.0 * r + 2.0
            && (c[1] - my).abs() <= 0.6 * r
            && (c[2] - mz).abs() <= 0.9 * r
    }

    fn event(&mut self, e: RigEvent) {
        self.events.push((self.time_s, e));
    }

    fn drop_to_plate(&mut self) {
        self.hold = Hold::OnPlate;
        self.sphere[2] = self.plate_z + self.radius;
    }

    fn adhesion(&self) -> f64 {
        (self.params.adhesion * 20.0 / self.diameter_um()).min(1.0)
    }

    /// The physics after any move (module docs).
    fn settle(&mut self, stage_delta: Option<[f64; 3]>, finger_dz: f64) {
        let r = self.radius;
        match self.hold.clone() {
            Hold::OnPlate => {
                if self.squeeze() > 0.5 && self.blocks() {
                    let (l, rt) = (self.left_tip(), self.right_tip());
                    let dz = (l[2] - self.sphere[2])
                        .abs()
                        .max((rt[2] - self.sphere[2]).abs());
                    let quality = 1.0 - dz / (self.params.grasp_z_frac * r);
                    if quality > 0.0 {
                        self.hold = Hold::Grasped {
                            offset: sub(self.sphere, l),
                            quality,
                        };
                        let margin_um = self.margin(quality);
                        self.event(RigEvent::Grasped { quality, margin_um });
                    } else {
                        // Squeezed out off the equator: it pops away from the tips.
                        self.sphere[1] -= r / 2.0;
                        self.event(RigEvent::MissedGrasp);
                    }
                }
            }
            Hold::Grasped { offset, quality } => {
                self.sphere = add(self.left_tip(), offset);
                if self.squeeze() < -0.5 {
                    // Opened: released, unless it sticks to a finger.
                    if self.rng.f64() < self.adhesion() {
                        let side = if self.rng.f64() < 0.5 {
                            Side::Left
                        } else {
                            Side::Right
                        };
                        let tip = match side {
                            Side::Left => self.left_tip(),
                            Side::Right => self.right_tip(),
                        };
                        // On the finger's inner face.
                        let mut offset = sub(self.sphere, tip);
                        offset[0] = match side {
                            Side::Left => r,
                            Side::Right => -r,
                        };
                        self.hold = Hold::Stuck { side, offset };
                        self.event(RigEvent::Stuck { side });
                    } else {
                        self.drop_to_plate();
                        self.event(RigEvent::Released);
                    }
                    return;
                }
                if let Some(d) = stage_delta {
                    let onset = match self.last_stage_dir {
                        None => true,
                        Some(p) => p[0] * d[0] + p[1] * d[1] + p[2] * d[2] < 0.7,
                    };
                    if onset {
                        let margin_um = self.margin(quality);
                        let amplitude_um =
                            self.params.vibration_um * (self.rng.gauss() as f64).abs();
                        if amplitude_um > margin_um {
                            self.drop_to_plate();
                            self.event(RigEvent::Slipped {
                                amplitude_um,
                                margin_um,
                            });
                        }
                    }
                }
            }
            Hold::Stuck { side, offset } => {
                let tip = match side {
                    Side::Left => self.left_tip(),
                    Side::Right => self.right_tip(),
                };
                self.sphere = add(tip, offset);
                // The other finger stops it.
                self.sphere[0] = self.sphere[0].max(self.left_tip()[0] + r);
                let touching =
                    self.right_free()[0] - self.left_tip()[0] <= self.diameter_um() + 2.5;
                if finger_dz < 0.0 && touching {
                    self.push_acc += -finger_dz;
                    if self.push_acc >= push_stroke_um(r) {
                        self.push_acc = 0.0;
                        if self.rng.f64() < 1.0 - self.adhesion() {
                            self.drop_to_plate();
                            self.event(RigEvent::PushedOff);
                        } else {
                            self.event(RigEvent::PushFailed);
                        }
                    }
                }
            }
        }
    }

    fn margin(&self, quality: f64) -> f64 {
        self.params.grip_um * quality * (self.squeeze() / 5.0).clamp(0.0, 1.0)
    }

    fn delivered(&mut self, delta: [f64; 3], scale: f64, noise: f64) -> [f64; 3] {
        let mut out = [0.0; 3];
        for (o, &d) in out.iter_mut().zip(&delta) {
            *o = d * scale
                + if d != 0.0 {
                    noise * self.rng.gauss() as f64
                } else {
                    0.0
                };
        }
        out
    }

    fn check_move(&self, delta: [f64; 3]) -> Result<()> {
        if self.halted {
            return Err(Error::Device("the hand is halted".into()));
        }
        if delta.iter().any(|v| !v.is_finite() || v.abs() > 1000.0) {
            return Err(Error::InvalidParameter(format!(
                "rig: move {delta:?} µm is not finite or beyond 1 mm"
            )));
        }
        Ok(())
    }

    /// The scene of the current sweep, z in sweep coordinates.
    fn scene(&self) -> SceneModel {
        let mut m = self.model.clone();
        let dz = [0.0, 0.0, -self.z0];
        m.objects.push(Object::Sphere(Sphere {
            center_um: add(self.sphere, dz),
            radius_um: self.radius,
            velocity_um_s: [0.0; 3],
        }));
        for (g, tip) in self.glass.iter().zip([self.left_tip(), self.right_tip()]) {
            let mut g = g.clone();
            g.tip_um = add(tip, dz);
            m.objects.push(Object::Glass(g));
        }
        m.plate_z_um = Some(self.plate_z - self.z0);
        m
    }
}

impl Hand for SimRig {
    fn move_stage(&mut self, delta_um: [f64; 3]) -> Result<()> {
        self.check_move(delta_um)?;
        if delta_um == [0.0; 3] {
            self.last_stage_dir = None;
            return Ok(());
        }
        let d = self.delivered(delta_um, self.stage_scale, self.params.stage_noise_um);
        self.stage = add(self.stage, d);
        let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt().max(1e-12);
        self.settle(Some(d), 0.0);
        self.last_stage_dir = Some([d[0] / n, d[1] / n, d[2] / n]);
        Ok(())
    }

    fn move_finger(&mut self, delta_um: [f64; 3]) -> Result<()> {
        self.check_move(delta_um)?;
        if delta_um == [0.0; 3] {
            return Ok(());
        }
        let d = self.delivered(delta_um, self.finger_scale, self.params.finger_noise_um);
        self.finger = add(self.finger, d);
        self.settle(None, d[2]);
        Ok(())
    }

    fn halt(&mut self) {
        self.halted = true;
        self.last_stage_dir = None;
    }

    fn is_halted(&self) -> bool {
        self.halted
    }
}

impl Microscope for SimRig {
    fn sweep(&mut self) -> Result<SweepData> {
        let period = self.period_s();
        // A period without stage motion ends any motion (the next is an onset).
        let cfg = self
            .params
            .sim_config(hash(self.seed, &[0x5EE9, self.sweeps]), self.swing);
        let (frames, plane_index) = if self.params.render {
            let stack = sim::render_model(&cfg, &self.scene())?;
            (stack.frames, stack.truth.plane_index)
        } else {
            (Vec::new(), Vec::new())
        };
        self.sweeps += 1;
        self.time_s += period;
        let dz = [0.0, 0.0, -self.z0];
        Ok(SweepData {
            frames,
            plane_index,
            geometry: Geometry {
                um_per_px: cfg.optics.um_per_px(),
                swing_um: self.swing,
                planes: cfg.planes(),
            },
            width: self.params.width,
            height: self.params.height,
            z0_um: self.z0,
            time_s: self.time_s,
            truth: Some(SweepTruth {
                left: add(self.left_tip(), dz),
                right: add(self.right_tip(), dz),
                sphere: SphereObs {
                    center_um: add(self.sphere, dz),
                    diameter_um: self.diameter_um(),
                },
            }),
        })
    }

    fn period_s(&self) -> f64 {
        self.params.frame as f64 / 30.0
    }

    fn set_sweep(&mut self, z0_um: f64, swing_um: f64) -> Result<()> {
        if self.halted {
            return Err(Error::Device("the hand is halted".into()));
        }
        let cfg = self.params.sim_config(0, swing_um);
        cfg.validate()?;
        if !z0_um.is_finite() {
            return Err(Error::InvalidParameter(format!(
                "rig: sweep start {z0_um} µm"
            )));
        }
        self.z0 = z0_um;
        self.swing = swing_um;
        Ok(())
    }

    fn sweep_range(&self) -> (f64, f64) {
        (self.z0, self.swing)
    }
}
