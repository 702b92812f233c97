//! A simulated two-fingered micro hand under the simulated microscope, built
//! to be as hard as paper A §V.B says the real one is:
//!
//! - **Piezos** ([`SimPiezo`]): 0–150 V, displacement `s·((1−h)·u + h·P(u)/(1−r))`
//!   with `u = V/150` and `P` a play (backlash) operator of radius `r` on
//!   `u`: a Prandtl–Ishlinskii hysteresis loop of relative width about
//!   `h·2r/(1−r)` (10 % of the stroke at the defaults) and a remanent
//!   displacement after going back to 0 V. The strain gauge reads the true
//!   displacement plus Gaussian noise.
//! - **Modules**: each needle's 3-DOF parallel-link module maps its three
//!   piezo displacements `p` to tip motion `J·δ + ε·G·(δ∘δ)/(s/2)` with
//!   `δ = p − p_rest`, `J` a seeded non-orthogonal 3×3 matrix (gains 1.5–2.5
//!   in x, y and 0.8–1.2 in z, ±30 % cross terms) that the algorithms never
//!   see, and a quadratic term of relative size `ε` (the mild nonlinearity).
//! - **FAM**: three piezos of strokes 250, 340 and 180 µm moving the upper
//!   needle's mount along seeded directions that are NOT orthogonal: about
//!   −z, +y and +x, each tilted by up to 15°.
//! - **Mount play**: each needle sits in its mount (screw and ball joint,
//!   paper A §V.B) with a play of ±`mount_play_um` per axis: the tip follows
//!   the mount only once the mount has pushed it by the play (a play
//!   operator per axis, applied at every observation of the rig).
//! - **Needles**: the layout of [`crate::sim::layout`] for
//!   [`Scene::Needles`]: roughly aligned by hand, upper 100–200 µm above
//!   the lower; the needles' in-image angles are set to diverge toward
//!   their bases (upper 1.5–3° up, lower 2–10° down), so that the two silhouettes do not touch at the
//!   image's right edge.
//!
//! Rendering: a sweep renders the whole stack at once through
//! [`crate::sim::render_model`] (the needles are static during a sweep, so
//! that is exact), with the sweep's SWING and FRAME and the objects shifted by
//! `−z0`; it is re-rendered when a piezo moves. The motorised stage has no
//! specimen on it in this scene: it only keeps its position.

use super::{
    add, sub, Camera, FocusDrive, Grab, Needle, PiezoBank, Rig, Roi, Stage, SweepSpec, TruthTip,
    MAX_VOLTS,
};
use crate::error::{Error, Result};
use crate::frame::Frame;
use crate::sim::rng::{hash, Rng};
use crate::sim::scene::{Object, SceneModel};
use crate::sim::{self, Scene, SimConfig};

/// A piezo actuator with hysteresis and a noisy strain gauge.
#[derive(Debug, Clone)]
pub struct SimPiezo {
    /// Displacement at 150 V on the way up, µm.
    pub stroke_um: f64,
    /// Weight `h` of the hysteretic part.
    pub hysteresis: f64,
    /// Radius `r` of the play operator on `u = V/150`.
    pub radius: f64,
    /// Gauge noise, µm RMS.
    pub gauge_noise_um: f64,
    /// A broken actuator (for tests): it never moves.
    pub stuck: bool,
    volts: f64,
    play: f64,
}

impl SimPiezo {
    pub fn new(stroke_um: f64, hysteresis: f64, gauge_noise_um: f64) -> Self {
        SimPiezo {
            stroke_um,
            hysteresis,
            radius: 0.25,
            gauge_noise_um,
            stuck: false,
            volts: 0.0,
            play: 0.0,
        }
    }

    fn apply(&mut self, volts: f64) {
        self.volts = volts;
        let u = volts / MAX_VOLTS;
        self.play = self.play.clamp(u - self.radius, u + self.radius);
    }

    /// The true displacement, µm.
    pub fn displacement_um(&self) -> f64 {
        if self.stuck {
            return 0.0;
        }
        let u = self.volts / MAX_VOLTS;
        let h = self.hysteresis;
        self.stroke_um * ((1.0 - h) * u + h * self.play / (1.0 - self.radius))
    }
}

/// Every source of error of the simulated rig, each with its default.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SimRigParams {
    /// Seeds the layout, the hidden Jacobians and directions, and all noise.
    pub seed: u64,
    pub width: u32,
    pub height: u32,
    /// FAM piezo strokes, µm (PZT1 ≈ −z, PZT2 ≈ +y, PZT3 ≈ +x).
    pub fam_stroke_um: [f64; 3],
    /// Largest tilt of a FAM direction from its nominal axis, degrees.
    pub fam_tilt_deg: f64,
    /// Stroke of each module piezo, µm.
    pub module_stroke_um: f64,
    /// Hysteresis weight `h` of every piezo (0.15: a loop 10 % of the stroke wide).
    pub hysteresis: f64,
    /// Strain-gauge noise, µm RMS.
    pub gauge_noise_um: f64,
    /// Relative size ε of the modules' quadratic term.
    pub nonlinearity: f64,
    /// Play of each needle in its mount, ± µm per axis.
    pub mount_play_um: f64,
    /// Shot and read noise of the camera.
    pub camera_noise: bool,
    /// Breaks one piezo (for tests): `(bank, channel)`.
    #[serde(default)]
    pub stuck: Option<(SimBank, usize)>,
}

impl Default for SimRigParams {
    fn default() -> Self {
        SimRigParams {
            seed: 1,
            width: 512,
            height: 512,
            fam_stroke_um: [250.0, 340.0, 180.0],
            fam_tilt_deg: 15.0,
            module_stroke_um: 20.0,
            hysteresis: 0.15,
            gauge_noise_um: 0.02,
            nonlinearity: 0.01,
            mount_play_um: 0.3,
            camera_noise: true,
            stuck: None,
        }
    }
}

/// The simulated rig's piezo banks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SimBank {
    Fam,
    UpperModule,
    LowerModule,
}

/// Three piezos and their gauge noise.
#[derive(Debug, Clone)]
pub struct SimPiezos {
    pub piezos: [SimPiezo; 3],
    rng: Rng,
}

impl PiezoBank for SimPiezos {
    fn channels(&self) -> usize {
        3
    }
    fn apply(&mut self, ch: usize, volts: f64) -> Result<()> {
        let p = self.piezos.get_mut(ch).ok_or_else(|| {
            Error::InvalidParameter(format!("piezo channel {ch} does not exist (0..3)"))
        })?;
        if !(volts.is_finite() && (0.0..=MAX_VOLTS).contains(&volts)) {
            return Err(Error::InvalidParameter(format!(
                "piezo channel {ch}: {volts} V is outside 0–{MAX_VOLTS} V"
            )));
        }
        p.apply(volts);
        Ok(())
    }
    fn volts(&self, ch: usize) -> Result<f64> {
        self.piezos.get(ch).map(|p| p.volts).ok_or_else(|| {
            Error::InvalidParameter(format!("piezo channel {ch} does not exist (0..3)"))
        })
    }
    fn displacement_um(&mut self, ch: usize) -> Result<f64> {
        let p = self.piezos.get(ch).ok_or_else(|| {
            Error::InvalidParameter(format!("piezo channel {ch} does not exist (0..3)"))
        })?;
        Ok(p.displacement_um() + p.gauge_noise_um * self.rng.gauss() as f64)
    }
}

impl SimPiezos {
    fn displacements(&self) -> [f64; 3] {
        std::array::from_fn(|i| self.piezos[i].displacement_um())
    }
}

/// A needle's 3-DOF module: its hidden Jacobian and nonlinearity.
#[derive(Debug, Clone)]
pub struct SimModule {
    pub piezos: SimPiezos,
    /// Tip motion per µm of piezo displacement (hidden from the algorithms).
    pub jacobian: [[f64; 3]; 3],
    nonlinear: [[f64; 3]; 3],
    rest: [f64; 3],
}

impl SimModule {
    fn motion(&self, eps: f64, half_stroke: f64) -> [f64; 3] {
        let p = self.piezos.displacements();
        let d: [f64; 3] = std::array::from_fn(|j| p[j] - self.rest[j]);
        std::array::from_fn(|i| {
            (0..3)
                .map(|j| {
                    self.jacobian[i][j] * d[j]
                        + eps * self.nonlinear[i][j] * d[j] * d[j] / half_stroke
                })
                .sum()
        })
    }
}

/// The simulated rig (implements every device trait and [`Rig`]).
pub struct SimRig {
    pub params: SimRigParams,
    model: SceneModel,
    /// Indices of the upper and lower glass in `model.objects`.
    glass: [usize; 2],
    /// Mount positions at rest, µm.
    base: [[f64; 3]; 2],
    pub fam: SimPiezos,
    /// FAM unit directions (hidden from the algorithms).
    pub fam_dirs: [[f64; 3]; 3],
    fam_rest: [f64; 3],
    pub modules: [SimModule; 2],
    /// Tip positions (after the mount play), µm.
    tips: [[f64; 3]; 2],
    stage: SimStage,
    roi: Option<Roi>,
    selected: SimBank,
    focus_z: f64,
    sweep: Option<SweepSpec>,
    cache: Option<(u64, Vec<Frame>)>,
    cursor: usize,
    generation: u64,
    renders: u64,
    /// Total time spent rendering, seconds.
    pub render_s: f64,
}

/// The motorised stage (no specimen in the needles scene).
#[derive(Debug, Clone, Default)]
pub struct SimStage {
    pos: [f64; 3],
}

/// Stage travel, ± µm per axis.
pub const STAGE_TRAVEL_UM: f64 = 10_000.0;

impl Stage for SimStage {
    fn move_to(&mut self, xyz: [f64; 3]) -> Result<()> {
        if xyz
            .iter()
            .all(|v| v.is_finite() && v.abs() <= STAGE_TRAVEL_UM)
        {
            self.pos = xyz;
            Ok(())
        } else {
            Err(Error::InvalidParameter(format!(
                "stage position {xyz:?} µm is outside ±{STAGE_TRAVEL_UM} µm"
            )))
        }
    }
    fn position_um(&self) -> [f64; 3] {
        self.pos
    }
}

fn unit(v: [f64; 3]) -> [f64; 3] {
    let n = super::norm(v);
    [v[0] / n, v[1] / n, v[2] / n]
}

/// `axis` tilted by up to `max_deg` in a seeded direction.
fn tilted(axis: usize, sign: f64, max_deg: f64, rng: &mut Rng) -> [f64; 3] {
    let th = rng.range(0.3, 1.0) * max_deg.to_radians();
    let phi = rng.range(0.0, std::f64::consts::TAU);
    let mut v = [0.0; 3];
    v[axis] = sign;
    let (a, b) = ((axis + 1) % 3, (axis + 2) % 3);
    v[a] = th.tan() * phi.cos();
    v[b] = th.tan() * phi.sin();
    unit(v)
}

impl SimRig {
    /// Builds the rig of `params.seed`: FAM at rest (PZT1 0 V, PZT2–3 75 V),
    /// modules at rest (75 V), tips where [`sim::layout`] puts them.
    pub fn new(params: SimRigParams) -> Result<Self> {
        let p = &params;
        let ok = p.fam_stroke_um.iter().all(|s| s.is_finite() && *s > 0.0)
            && p.module_stroke_um.is_finite()
            && p.module_stroke_um > 0.0
            && (0.0..1.0).contains(&p.hysteresis)
            && p.gauge_noise_um.is_finite()
            && p.gauge_noise_um >= 0.0
            && p.nonlinearity.is_finite()
            && p.nonlinearity.abs() <= 0.5
            && p.mount_play_um.is_finite()
            && p.mount_play_um >= 0.0
            && p.fam_tilt_deg.is_finite()
            && (0.0..60.0).contains(&p.fam_tilt_deg);
        if !ok {
            return Err(Error::InvalidParameter(format!(
                "simulated rig: bad parameters {params:?}"
            )));
        }
        let cfg = SimConfig {
            width: p.width,
            height: p.height,
            seed: p.seed,
            ..SimConfig::for_scene(Scene::Needles)
        };
        cfg.validate()?;
        let mut model = sim::layout(&cfg);
        // The two modules hold their needles at diverging angles (bases
        // apart toward the right edge), as a hand-aligned pair is set up so
        // that the glass does not touch: the upper one rises toward its
        // base (−y) by 1.5–3° (so that its shaft leaves by the right edge
        // even with its tip near the top), the lower one falls (+y) by 2–10°.
        for o in &mut model.objects {
            if let Object::Glass(g) = o {
                let a = g.direction_deg.abs();
                match g.name.as_str() {
                    "upper" => g.direction_deg = -(1.5 + 0.2 * a),
                    "lower" => g.direction_deg = 2.0 + a,
                    _ => {}
                }
            }
        }
        let find = |name: &str| {
            model
                .objects
                .iter()
                .position(|o| matches!(o, Object::Glass(g) if g.name == name))
                .ok_or_else(|| Error::NotFound(format!("needles scene has no {name} glass")))
        };
        let glass = [find("upper")?, find("lower")?];
        let tip_of = |i: usize| match &model.objects[i] {
            Object::Glass(g) => g.tip_um,
            _ => [0.0; 3],
        };
        let base = [tip_of(glass[0]), tip_of(glass[1])];
        let mut rng = Rng::stream(p.seed, &[0x4A4D]);
        let piezos = |stroke: [f64; 3], tag: u64, stuck: Option<usize>| {
            let mut bank = SimPiezos {
                piezos: std::array::from_fn(|i| {
                    SimPiezo::new(stroke[i], p.hysteresis, p.gauge_noise_um)
                }),
                rng: Rng::stream(p.seed, &[0x6A06E, tag]),
            };
            if let Some(ch) = stuck {
                if let Some(pz) = bank.piezos.get_mut(ch) {
                    pz.stuck = true;
                }
            }
            bank
        };
        let stuck_in = |b: SimBank| p.stuck.filter(|s| s.0 == b).map(|s| s.1);
        let mut fam = piezos(p.fam_stroke_um, 0, stuck_in(SimBank::Fam));
        let fam_dirs = [
            tilted(2, -1.0, p.fam_tilt_deg, &mut rng),
            tilted(1, 1.0, p.fam_tilt_deg, &mut rng),
            tilted(0, 1.0, p.fam_tilt_deg, &mut rng),
        ];
        for (ch, v) in [(0, 0.0), (1, 75.0), (2, 75.0)] {
            fam.apply(ch, v)?;
        }
        let fam_rest = fam.displacements();
        let mut module = |tag: u64, bank: SimBank| -> Result<SimModule> {
            let s = p.module_stroke_um;
            let mut piezos = piezos([s; 3], tag, stuck_in(bank));
            for ch in 0..3 {
                piezos.apply(ch, 75.0)?;
            }
            let gains = [
                rng.range(1.5, 2.5),
                rng.range(1.5, 2.5),
                rng.range(0.8, 1.2),
            ];
            let jacobian = std::array::from_fn(|i| {
                std::array::from_fn(|j| gains[i] * if i == j { 1.0 } else { rng.range(-0.3, 0.3) })
            });
            let nonlinear =
                std::array::from_fn(|i| std::array::from_fn(|_| gains[i] * rng.range(-1.0, 1.0)));
            let rest = piezos.displacements();
            Ok(SimModule {
                piezos,
                jacobian,
                nonlinear,
                rest,
            })
        };
        let modules = [
            module(1, SimBank::UpperModule)?,
            module(2, SimBank::LowerModule)?,
        ];
        Ok(SimRig {
            params,
            model,
            glass,
            base,
            fam,
            fam_dirs,
            fam_rest,
            modules,
            tips: base,
            stage: SimStage::default(),
            roi: None,
            selected: SimBank::Fam,
            focus_z: 0.0,
            sweep: None,
            cache: None,
            cursor: 0,
            generation: 0,
            renders: 0,
            render_s: 0.0,
        })
    }

    /// The needle mounts' positions now (before the play), µm.
    fn mounts(&self) -> [[f64; 3]; 2] {
        let eps = self.params.nonlinearity;
        let hs = self.params.module_stroke_um / 2.0;
        let f = self.fam.displacements();
        let mut upper = add(self.base[0], self.modules[0].motion(eps, hs));
        for (k, dir) in self.fam_dirs.iter().enumerate() {
            upper = add(upper, super::scale(*dir, f[k] - self.fam_rest[k]));
        }
        let lower = add(self.base[1], self.modules[1].motion(eps, hs));
        [upper, lower]
    }

    /// The tips now: each follows its mount within the play.
    fn current_tips(&self) -> [[f64; 3]; 2] {
        let b = self.params.mount_play_um;
        let m = self.mounts();
        std::array::from_fn(|n| {
            std::array::from_fn(|i| self.tips[n][i].clamp(m[n][i] - b, m[n][i] + b))
        })
    }

    /// Applies the play: the tips move to where the mounts pushed them.
    fn settle(&mut self) {
        self.tips = self.current_tips();
    }

    /// The true tip of `needle`, µm (focus-drive frame).
    pub fn true_tip(&self, needle: Needle) -> [f64; 3] {
        self.current_tips()[needle.index()]
    }

    /// The FAM's true workspace vectors t1, t2, t3 (µm over 0–150 V on the
    /// way up, ignoring hysteresis), for reports.
    pub fn true_fam_vectors(&self) -> [[f64; 3]; 3] {
        std::array::from_fn(|k| super::scale(self.fam_dirs[k], self.params.fam_stroke_um[k]))
    }

    /// Sweeps rendered so far.
    pub fn renders(&self) -> u64 {
        self.renders
    }

    fn render(&mut self, spec: SweepSpec) -> Result<Vec<Frame>> {
        let t0 = std::time::Instant::now();
        self.settle();
        let mut model = self.model.clone();
        let upp = self.um_per_px();
        let roi = self.roi.unwrap_or(Roi {
            x0: 0,
            y0: 0,
            width: self.params.width,
            height: self.params.height,
        });
        let shift = [roi.x0 as f64 * upp, roi.y0 as f64 * upp, spec.z0_um];
        for n in 0..2 {
            if let Object::Glass(g) = &mut model.objects[self.glass[n]] {
                g.tip_um = sub(self.tips[n], shift);
            }
        }
        let cfg = SimConfig {
            width: roi.width,
            height: roi.height,
            seed: hash(self.params.seed, &[0x5EE9, self.renders]),
            swing_um: spec.swing_um,
            frame: spec.frame,
            noise: self.params.camera_noise,
            ..SimConfig::for_scene(Scene::Needles)
        };
        self.renders += 1;
        let stack = sim::render_model(&cfg, &model)?;
        self.render_s += t0.elapsed().as_secs_f64();
        Ok(stack.frames)
    }
}

impl FocusDrive for SimRig {
    fn move_to(&mut self, z_um: f64) -> Result<()> {
        if !z_um.is_finite() {
            return Err(Error::InvalidParameter(format!("focus z {z_um} µm")));
        }
        self.sweep = None;
        self.focus_z = z_um;
        Ok(())
    }
    fn z_um(&self) -> f64 {
        self.focus_z
    }
    fn start_sweep(&mut self, spec: SweepSpec) -> Result<()> {
        spec.validate()?;
        self.sweep = Some(spec);
        self.cache = None;
        self.cursor = 0;
        self.focus_z = spec.z0_um;
        Ok(())
    }
    fn stop_sweep(&mut self) -> Result<()> {
        self.sweep = None;
        self.cache = None;
        Ok(())
    }
}

impl Camera for SimRig {
    fn grab(&mut self) -> Result<Grab> {
        let spec = match self.sweep {
            Some(s) => s,
            None => {
                // One focal image: the first plane of a very thin stack.
                let spec = SweepSpec {
                    z0_um: self.focus_z,
                    swing_um: 1e-3,
                    frame: 1,
                };
                let frame = self.render(spec)?.swap_remove(0);
                return Ok(Grab {
                    frame,
                    z_um: self.focus_z,
                });
            }
        };
        let fresh = matches!(&self.cache, Some((g, _)) if *g == self.generation);
        if !fresh {
            let frames = self.render(spec)?;
            self.cache = Some((self.generation, frames));
        }
        let n = spec.planes();
        let k = self.cursor % n;
        self.cursor += 1;
        self.focus_z = spec.plane_z(k);
        let frame = self
            .cache
            .as_ref()
            .map(|c| c.1[k].clone())
            .ok_or_else(|| Error::Device("simulated camera: no frames rendered".into()))?;
        Ok(Grab {
            frame,
            z_um: self.focus_z,
        })
    }
    fn um_per_px(&self) -> f64 {
        SimConfig::for_scene(Scene::Needles).optics.um_per_px()
    }
    fn sensor_size(&self) -> (u32, u32) {
        (self.params.width, self.params.height)
    }
    fn set_roi(&mut self, roi: Option<Roi>) -> Result<()> {
        if let Some(r) = roi {
            let ok = r.width >= 8
                && r.height >= 8
                && r.x0 as u64 + r.width as u64 <= self.params.width as u64
                && r.y0 as u64 + r.height as u64 <= self.params.height as u64;
            if !ok {
                return Err(Error::InvalidParameter(format!(
                    "camera ROI {r:?} is not inside the {}x{} sensor (at least 8x8)",
                    self.params.width, self.params.height
                )));
            }
        }
        self.roi = roi;
        self.cache = None;
        Ok(())
    }
    fn roi(&self) -> Option<Roi> {
        self.roi
    }
}

impl SimRig {
    fn selected_piezos(&self) -> &SimPiezos {
        match self.selected {
            SimBank::Fam => &self.fam,
            SimBank::UpperModule => &self.modules[0].piezos,
            SimBank::LowerModule => &self.modules[1].piezos,
        }
    }

    fn selected_piezos_mut(&mut self) -> &mut SimPiezos {
        match self.selected {
            SimBank::Fam => &mut self.fam,
            SimBank::UpperModule => &mut self.modules[0].piezos,
            SimBank::LowerModule => &mut self.modules[1].piezos,
        }
    }

    /// Selects the bank that [`PiezoBank`] on the rig drives.
    pub fn select(&mut self, bank: SimBank) -> &mut Self {
        self.selected = bank;
        self
    }
}

/// The bank last selected by [`Rig::fam`], [`Rig::module`] or
/// [`SimRig::select`]; a move re-renders the next sweep and settles the play.
impl PiezoBank for SimRig {
    fn channels(&self) -> usize {
        3
    }
    fn apply(&mut self, ch: usize, volts: f64) -> Result<()> {
        self.selected_piezos_mut().apply(ch, volts)?;
        self.generation += 1;
        self.settle();
        Ok(())
    }
    fn volts(&self, ch: usize) -> Result<f64> {
        self.selected_piezos().volts(ch)
    }
    fn displacement_um(&mut self, ch: usize) -> Result<f64> {
        self.selected_piezos_mut().displacement_um(ch)
    }
}

impl Rig for SimRig {
    fn focus(&mut self) -> &mut dyn FocusDrive {
        self
    }
    fn camera(&mut self) -> &mut dyn Camera {
        self
    }
    fn fam(&mut self) -> &mut dyn PiezoBank {
        self.select(SimBank::Fam)
    }
    fn module(&mut self, needle: Needle) -> &mut dyn PiezoBank {
        self.select(match needle {
            Needle::Upper => SimBank::UpperModule,
            Needle::Lower => SimBank::LowerModule,
        })
    }
    fn stage(&mut self) -> &mut dyn Stage {
        &mut self.stage
    }
    fn ground_truth(&self) -> Option<Vec<TruthTip>> {
        let t = self.current_tips();
        Some(
            [Needle::Upper, Needle::Lower]
                .iter()
                .map(|n| TruthTip {
                    name: n.name().into(),
                    tip_um: t[n.index()],
                })
                .collect(),
        )
    }
}
