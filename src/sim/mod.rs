//! The synthetic brightfield microscope: focal stacks of a 3D scene with their
//! ground truth, seeded and deterministic (the same seed gives the same
//! frames, bit for bit, on any number of threads).
//!
//! ```
//! use allfocus::sim::{self, Scene, SimConfig};
//! let cfg = SimConfig { scene: Scene::Surface, width: 64, height: 48, frame: 1, ..SimConfig::default() };
//! let stack = sim::render(&cfg)?;
//! assert_eq!(stack.frames.len(), 30); // N = 30·FRAME (paper B Eq. 2)
//! let result = stack.run_stacker(allfocus::Backend::Cpu)?;
//! let report = allfocus::eval::evaluate(&stack.truth, &result)?;
//! assert!(report.depth.rmse_um.is_finite());
//! # Ok::<(), allfocus::Error>(())
//! ```
//!
//! Image formation, per frame with focal plane `z_f` (see [`optics`] for the
//! blur and [`scene`] for the objects): every object is a thin transmission
//! mask `T = 1 + m` at depth `z(x, y)`. An object whose depth varies (the
//! surface's height field, an inclined finger) is cut into depth slices
//! `slice_um` apart; each pixel's `m` is shared linearly between the two
//! slices around its depth, so the result varies smoothly with depth. Each
//! slice is blurred by its own defocus `σ(z_slice − z_f)`, and the slices of
//! an object add up to its defocused transmission `T_f = 1 + Σ blur(m_slice)`
//! ([`layers`]: only tiles with content are blurred, strong blurs on a
//! downsampled pyramid, O(1) per pixel for any σ). Objects then composite by
//! multiplying their blurred transmissions onto the illumination, back to
//! front (transmission multiplies, so the order does not change the image),
//! so an object's out-of-focus blur spreads over whatever lies behind it, as
//! transmitted light does. The camera ([`camera`]) digitises the result with
//! shot and read noise.
//!
//! The default slice spacing `max(d/2, DOF/16)` is converged: on the surface
//! scene (512², SWING 80, FRAME 2) slicing 4× finer moved the stacker's depth
//! MAE by about 1 %. 512×512×60 frames render in about 1–1.5 s on 2 cores.
//!
//! The ground truth ([`Truth`]) renders the same scene with every slice in
//! focus and no noise, at the middle of the sweep.

pub mod camera;
pub mod demo_scene;
pub mod layers;
pub mod optics;
pub mod rng;
pub mod scene;
pub mod sweep;
pub mod truth;

use std::path::Path;
use std::str::FromStr;

use rayon::prelude::*;

pub use camera::Camera;
pub use demo_scene::DemoScene;
pub use optics::Optics;
pub use sweep::{Direction, Motion};
pub use truth::{GlassTruth, OccluderTruth, SphereTruth, SurfaceTruth, Truth};

use crate::error::{Error, Result};
use crate::frame::{Frame, PixelFormat};
use crate::stack::{Backend, StackConfig, StackResult, Stacker, MAX_PLANES};
use layers::{composite_defocused, composite_focused, Scratch, Sliced};
use rng::Rng;
use scene::{Grid, Layer, Object};

/// Which scene to lay out (from the seed).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Scene {
    /// A textured specimen on a smooth, tilted and curved height field.
    #[default]
    Surface,
    /// Paper B: two micro-fingers, tips up, and a microsphere beside them.
    Microhand,
    /// Transparent microspheres, 10–100 µm, resting on the glass plate.
    Spheres,
    /// Paper A: two needles from the right, tips at the left, 100–200 µm
    /// apart in z (use a SWING that reaches both, see [`SimConfig::for_scene`]).
    Needles,
    /// A flat textured specimen at 20 % of the sweep under a near, mostly
    /// opaque textured plate at 75 % (transmission 0.15–0.5) covering
    /// `x < 0.45·W` and a disc: the halo test scene (depth edges whose near
    /// side's blur spreads over the sharp far side).
    Occlusion,
}

impl Scene {
    pub const ALL: [Scene; 5] = [
        Scene::Surface,
        Scene::Microhand,
        Scene::Spheres,
        Scene::Needles,
        Scene::Occlusion,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Scene::Surface => "surface",
            Scene::Microhand => "microhand",
            Scene::Spheres => "spheres",
            Scene::Needles => "needles",
            Scene::Occlusion => "occlusion",
        }
    }
}

impl FromStr for Scene {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        Scene::ALL
            .into_iter()
            .find(|k| k.name().eq_ignore_ascii_case(s))
            .ok_or_else(|| {
                Error::InvalidParameter(format!(
                    "unknown scene {s:?} (surface, microhand, spheres, needles, occlusion)"
                ))
            })
    }
}

impl FromStr for Direction {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "up" => Ok(Direction::Up),
            "down" => Ok(Direction::Down),
            _ => Err(Error::InvalidParameter(format!(
                "unknown sweep direction {s:?} (up, down)"
            ))),
        }
    }
}

/// Everything that defines a simulated stack. Defaults: paper B §4 (20×/0.45,
/// SWING 80 µm, FRAME 2, so 60 planes 1.33 µm apart), 512×512 8-bit frames
/// with noise, an up-sweep without vibration or motion.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SimConfig {
    pub scene: Scene,
    pub seed: u64,
    pub width: u32,
    pub height: u32,
    /// SWING, µm (paper B §2.1).
    pub swing_um: f64,
    /// FRAME (paper B Eq. 2–3): the sweep has N = 30·FRAME planes.
    pub frame: u32,
    /// 8, 12 or 16 (12 and 16 are stored in Gray16).
    pub bit_depth: u8,
    /// Shot and read noise on or off.
    pub noise: bool,
    pub camera: Camera,
    pub optics: Optics,
    pub direction: Direction,
    /// RMS jitter of each frame's focal z, µm.
    pub vibration_um: f64,
    pub motion: Motion,
    /// Camera frame rate (1000 in paper B §2.1); sets how far objects move.
    pub fps: f64,
    /// Adds a micropipette to the scene.
    pub pipette: bool,
    /// Depth slice spacing of the renderer, µm; `None`: `max(d/2, DOF/16)`.
    pub slice_um: Option<f64>,
    /// Diameter of the microhand scene's sphere, µm; `None`: seeded, 20–96.
    #[serde(default)]
    pub sphere_diameter_um: Option<f64>,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            scene: Scene::Surface,
            seed: 1,
            width: 512,
            height: 512,
            swing_um: 80.0,
            frame: 2,
            bit_depth: 8,
            noise: true,
            camera: Camera::default(),
            optics: Optics::default(),
            direction: Direction::Up,
            vibration_um: 0.0,
            motion: Motion::default(),
            fps: 1000.0,
            pipette: false,
            slice_um: None,
            sphere_diameter_um: None,
        }
    }
}

/// Largest frame side accepted.
pub const MAX_SIDE: u32 = 8192;
/// Most samples (pixels × planes) one stack may have.
pub const MAX_SAMPLES: u64 = 1 << 31;

impl SimConfig {
    /// The defaults, with a SWING and FRAME suited to the scene: paper A's
    /// needles lie 100–200 µm apart in z, so `Needles` sweeps 240 µm in 1 µm
    /// planes (FRAME 8), like paper A §V.B's 1 µm steps.
    pub fn for_scene(scene: Scene) -> Self {
        let mut c = SimConfig {
            scene,
            ..SimConfig::default()
        };
        if scene == Scene::Needles {
            c.swing_um = 240.0;
            c.frame = 8;
        }
        c
    }

    /// N = 30·FRAME (paper B Eq. 2).
    pub fn planes(&self) -> usize {
        30 * self.frame as usize
    }

    /// d = SWING/N, µm (paper B Eq. 2).
    pub fn plane_um(&self) -> f64 {
        self.swing_um / self.planes() as f64
    }

    pub fn format(&self) -> PixelFormat {
        if self.bit_depth == 8 {
            PixelFormat::Gray8
        } else {
            PixelFormat::Gray16
        }
    }

    /// The pixel grid of the frames.
    pub fn grid(&self) -> Grid {
        Grid {
            width: self.width as usize,
            height: self.height as usize,
            um_per_px: self.optics.um_per_px(),
        }
    }

    /// z of the last focal plane, (N−1)·d: the scene's reachable depths are
    /// `[0, z_top]`.
    pub fn z_top_um(&self) -> f64 {
        (self.planes() as f64 - 1.0) * self.plane_um()
    }

    /// The depth slice spacing the renderer uses.
    pub fn effective_slice_um(&self) -> f64 {
        self.slice_um
            .unwrap_or_else(|| (self.plane_um() / 2.0).max(self.optics.depth_of_field_um() / 16.0))
    }

    /// Rejects every configuration the simulator cannot render sensibly.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::InvalidParameter(format!("sim: {m}")));
        if self.width < 8 || self.height < 8 || self.width > MAX_SIDE || self.height > MAX_SIDE {
            return bad(format!(
                "frame size {}x{} is outside 8..={MAX_SIDE}",
                self.width, self.height
            ));
        }
        if self.frame == 0 || self.planes() > MAX_PLANES {
            return bad(format!(
                "FRAME {} gives {} planes: 1..={MAX_PLANES} are supported",
                self.frame,
                self.planes()
            ));
        }
        let samples = self.width as u64 * self.height as u64 * self.planes() as u64;
        if samples > MAX_SAMPLES {
            return bad(format!(
                "{samples} samples in the stack, at most {MAX_SAMPLES}"
            ));
        }
        if !(self.swing_um.is_finite() && self.swing_um > 0.0 && self.swing_um <= 10_000.0) {
            return bad(format!("SWING {} µm is outside (0, 10000]", self.swing_um));
        }
        if ![8, 12, 16].contains(&self.bit_depth) {
            return bad(format!("bit depth {} (8, 12 or 16)", self.bit_depth));
        }
        if !(self.vibration_um.is_finite()
            && self.vibration_um >= 0.0
            && self.vibration_um <= self.swing_um)
        {
            return bad(format!(
                "vibration {} µm is outside [0, SWING]",
                self.vibration_um
            ));
        }
        if !(self.fps.is_finite() && self.fps > 0.0 && self.fps <= 1e7) {
            return bad(format!("fps {} is outside (0, 1e7]", self.fps));
        }
        let v = self
            .motion
            .glass_um_s
            .iter()
            .chain(&self.motion.spheres_um_s);
        if v.clone().any(|v| !(v.is_finite() && v.abs() <= 1e6)) {
            return bad("velocities must be finite and at most 1e6 µm/s".into());
        }
        if let Some(d) = self.sphere_diameter_um {
            if !(d.is_finite() && (1.0..=1000.0).contains(&d)) {
                return bad(format!("sphere diameter {d} µm is outside [1, 1000]"));
            }
        }
        self.optics.validate()?;
        self.camera.validate()?;
        let s = self.effective_slice_um();
        if !(s.is_finite() && s > 0.0) || (self.swing_um + 1000.0) / s > 1e5 {
            return bad(format!(
                "slice spacing {s} µm is too fine for a SWING of {} µm",
                self.swing_um
            ));
        }
        Ok(())
    }
}

/// A rendered stack: the frames in file order and their ground truth. A
/// down-sweep's first frame is plane N−1: push frame i as plane
/// `truth.plane_index[i]` (as [`SimStack::run_stacker`] does).
#[derive(Debug, Clone)]
pub struct SimStack {
    pub config: SimConfig,
    /// Frame i was taken at nominal plane `truth.plane_index[i]`.
    pub frames: Vec<Frame>,
    pub truth: Truth,
}

impl SimStack {
    /// The stacker configuration matching this stack.
    pub fn stack_config(&self) -> StackConfig {
        StackConfig::new(
            self.truth.width,
            self.truth.height,
            self.truth.format(),
            self.truth.planes,
        )
        .with_swing(self.truth.swing_um as f32)
    }

    /// The frames in plane order (plane 0 first), as the focal-stack
    /// locators take them.
    pub fn frames_in_plane_order(&self) -> Vec<Frame> {
        let mut frames = self.frames.clone();
        for (f, &k) in self.frames.iter().zip(&self.truth.plane_index) {
            frames[k] = f.clone();
        }
        frames
    }

    /// Runs one sweep through a [`Stacker`], pushing frames in file order
    /// with their nominal planes.
    pub fn run_stacker(&self, backend: Backend) -> Result<StackResult> {
        let mut stacker = Stacker::new(self.stack_config(), backend)?;
        for (frame, &plane) in self.frames.iter().zip(&self.truth.plane_index) {
            stacker.push(frame, plane)?;
        }
        stacker.finish()
    }
}

/// Renders the focal stack and its ground truth, the scene laid out from
/// `cfg.scene` and `cfg.seed`.
pub fn render(cfg: &SimConfig) -> Result<SimStack> {
    cfg.validate()?;
    let model = layout(cfg);
    render_model(cfg, &model)
}

/// The scene `cfg` lays out from its seed (what [`render`] draws), for a
/// caller that moves its objects and renders it with [`render_model`].
pub fn layout(cfg: &SimConfig) -> scene::SceneModel {
    scene::build(cfg, &cfg.grid(), sweep::schedule(cfg).z_top())
}

/// Renders the focal stack of a scene the caller laid out (a simulated rig
/// that places its fingers where its piezos put them), through the optics,
/// camera and sweep of `cfg`; `cfg.scene` and `cfg.seed`'s layout are not
/// used, the seed still drives the noise and vibration.
pub fn render_model(cfg: &SimConfig, model: &scene::SceneModel) -> Result<SimStack> {
    cfg.validate()?;
    let grid = cfg.grid();
    let sweep = sweep::schedule(cfg);
    let z_top = sweep.z_top();
    let step = cfg.effective_slice_um();
    let illumination = model.illumination.image(&grid);

    // Every object at the truth time; static ones serve every frame too.
    let truth_layers: Vec<Layer> = model
        .objects
        .par_iter()
        .map(|o| o.rasterise(&grid, 0.0))
        .collect();
    let focal = sweep
        .focal_z_um
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &z| {
            (lo.min(z), hi.max(z))
        });
    let sliced: Vec<Option<Sliced>> = model
        .objects
        .par_iter()
        .zip(&truth_layers)
        .map(|(o, l)| {
            o.is_static()
                .then(|| Sliced::new(l.clone(), step, &grid, &cfg.optics, focal))
        })
        .collect();

    let frames = (0..sweep.planes)
        .into_par_iter()
        .map_init(
            || Scratch::new(&grid),
            |scratch, i| {
                let dt = sweep.time_s[i] - sweep.truth_time_s;
                let mut img = illumination.clone();
                for (obj, st) in model.objects.iter().zip(&sliced) {
                    let moving;
                    let sl = match st {
                        Some(s) => s,
                        None => {
                            let z = sweep.focal_z_um[i];
                            moving = Sliced::new(
                                obj.rasterise(&grid, dt),
                                step,
                                &grid,
                                &cfg.optics,
                                (z, z),
                            );
                            &moving
                        }
                    };
                    composite_defocused(
                        &mut img,
                        scratch,
                        sl,
                        sweep.focal_z_um[i],
                        &cfg.optics,
                        &grid,
                    );
                }
                let mut rng = Rng::stream(cfg.seed, &[0xCA3E, i as u64]);
                let noise = cfg.noise.then_some(&mut rng);
                cfg.camera
                    .expose(&img, cfg.width, cfg.height, cfg.bit_depth, noise)
            },
        )
        .collect::<Result<Vec<Frame>>>()?;

    // Ground truth: everything in focus, no noise.
    let mut img = illumination;
    let mut scratch = Scratch::new(&grid);
    for l in &truth_layers {
        composite_focused(&mut img, &mut scratch, l, &cfg.optics, &grid);
    }
    let aif = cfg
        .camera
        .expose(&img, cfg.width, cfg.height, cfg.bit_depth, None)?;
    let (depth_um, depth_mask) = truth_depth(&model.objects, &truth_layers, &grid, z_top);
    let truth = make_truth(cfg, &sweep, model, aif, depth_um, depth_mask);
    Ok(SimStack {
        config: cfg.clone(),
        frames,
        truth,
    })
}

/// Depth of the object surface at each pixel (the last object drawn where
/// several overlap, NaN where none), and the mask where it is defined: one
/// object covering at least half the pixel, at a depth in `[0, z_top]`. An
/// occluding object ([`Object::occludes`]) hides what was drawn before it:
/// where it covers, it alone counts.
fn truth_depth(
    objects: &[Object],
    layers: &[Layer],
    grid: &Grid,
    z_top: f64,
) -> (Vec<f32>, Vec<bool>) {
    let n = grid.width * grid.height;
    let mut depth = vec![f32::NAN; n];
    let mut count = vec![0u8; n];
    for (o, l) in objects.iter().zip(layers) {
        let occludes = o.occludes();
        let r = l.rect;
        for j in 0..r.h {
            for i in 0..r.w {
                let k = j * r.w + i;
                if l.cover[k] >= 0.5 {
                    let p = (r.y0 + j) * grid.width + r.x0 + i;
                    depth[p] = l.z[k];
                    count[p] = if occludes {
                        1
                    } else {
                        count[p].saturating_add(1)
                    };
                }
            }
        }
    }
    let top = z_top as f32;
    let mask = depth
        .iter()
        .zip(&count)
        .map(|(&z, &c)| c == 1 && (0.0..=top).contains(&z))
        .collect();
    (depth, mask)
}

fn make_truth(
    cfg: &SimConfig,
    sweep: &sweep::Sweep,
    model: &scene::SceneModel,
    aif: Frame,
    depth_um: Vec<f32>,
    depth_mask: Vec<bool>,
) -> Truth {
    let mut fingers = Vec::new();
    let mut pipette = None;
    let mut spheres = Vec::new();
    let mut occluder = None;
    for o in &model.objects {
        match o {
            Object::Glass(g) => {
                let t = GlassTruth {
                    name: g.name.clone(),
                    tip_um: g.tip_um,
                    inclination_deg: g.inclination_deg,
                    direction_deg: g.direction_deg,
                    tip_radius_um: g.tip_radius_um,
                    velocity_um_s: g.velocity_um_s,
                };
                if g.kind == scene::GlassKind::Pipette {
                    pipette = Some(t);
                } else {
                    fingers.push(t);
                }
            }
            Object::Sphere(s) => spheres.push(SphereTruth {
                center_um: s.center_um,
                radius_um: s.radius_um,
                velocity_um_s: s.velocity_um_s,
            }),
            Object::Surface(_) => {}
            Object::Plate(p) => {
                occluder = Some(truth::OccluderTruth {
                    z_um: p.z_um(),
                    edge_x_um: p.edge_x_um,
                    disc_centre_um: p.disc_centre_um,
                    disc_radius_um: p.disc_radius_um,
                })
            }
        }
    }
    Truth {
        scene: cfg.scene,
        seed: cfg.seed,
        width: cfg.width,
        height: cfg.height,
        bit_depth: cfg.bit_depth,
        um_per_px: cfg.optics.um_per_px(),
        swing_um: cfg.swing_um,
        frame: cfg.frame,
        planes: sweep.planes,
        plane_um: sweep.plane_um,
        direction: cfg.direction,
        plane_index: sweep.plane_index.clone(),
        plane_z_um: sweep.focal_z_um.clone(),
        frame_time_s: sweep.time_s.clone(),
        truth_time_s: sweep.truth_time_s,
        optics: cfg.optics,
        depth_of_field_um: cfg.optics.depth_of_field_um(),
        plate_z_um: model.plate_z_um,
        surface: model.surface().map(|s| SurfaceTruth {
            z_min_um: s.z_min_um,
            z_max_um: s.z_max_um,
        }),
        fingers,
        pipette,
        spheres,
        occluder,
        mask_pixels: depth_mask.iter().filter(|&&m| m).count(),
        aif,
        depth_um,
        depth_mask,
        transforms: Vec::new(),
        gains: Vec::new(),
    }
}

/// The frames' motion of a non-telecentric, drifting rig: plane k's frame is
/// the scene seen through `T_k = about(s^d, d·rotation, d·drift)` about the
/// image centre, `d = k − N/2` planes from the middle plane, `s = 1 +
/// breathing/100`, the drift `(drift, drift/2)` px a plane. `T_k` maps a
/// middle-plane pixel to the frame's pixel.
pub fn plane_motion(
    planes: usize,
    width: u32,
    height: u32,
    breathing_pct: f64,
    drift_px: f64,
    rotation_deg: f64,
) -> Vec<crate::align::Transform> {
    let c = ((width as f64 - 1.0) / 2.0, (height as f64 - 1.0) / 2.0);
    (0..planes)
        .map(|k| {
            let d = k as f64 - (planes / 2) as f64;
            crate::align::Transform::about(
                (1.0 + breathing_pct / 100.0).powf(d),
                (d * rotation_deg).to_radians(),
                (d * drift_px, d * drift_px / 2.0),
                c,
            )
        })
        .collect()
}

/// Moves every frame of `stack` by [`plane_motion`] (bicubic, borders
/// repeated) and records the maps in `truth.transforms`.
pub fn apply_motion(
    stack: &mut SimStack,
    breathing_pct: f64,
    drift_px: f64,
    rotation_deg: f64,
) -> Result<()> {
    let t = &stack.truth;
    let motion = plane_motion(
        t.planes,
        t.width,
        t.height,
        breathing_pct,
        drift_px,
        rotation_deg,
    );
    let mut transforms = Vec::with_capacity(stack.frames.len());
    for (i, frame) in stack.frames.iter_mut().enumerate() {
        let m = motion[stack.truth.plane_index[i]];
        // The frame sampled at a pixel y shows the scene at T⁻¹·y.
        *frame = crate::align::warp::warp(frame, &m.inverse(), frame.width(), frame.height())?;
        transforms.push(m.m);
    }
    stack.truth.transforms = transforms;
    Ok(())
}

/// Flicker (`simulate --flicker PCT`): plane k's frame is brightened by a
/// gain drawn uniformly from `1 ± pct/100` (seeded; the middle plane, where
/// the truth images are, keeps gain 1), rounded and clamped as a camera
/// would; the gains are recorded in `truth.gains` (plane order).
pub fn apply_flicker(stack: &mut SimStack, pct: f64, seed: u64) -> Result<()> {
    let n = stack.truth.planes;
    let mut rng = rng::Rng::stream(seed, &[0xf11c]);
    let gains: Vec<f64> = (0..n)
        .map(|k| {
            let g = 1.0 + pct / 100.0 * rng.range(-1.0, 1.0);
            if k == n / 2 {
                1.0
            } else {
                g
            }
        })
        .collect();
    for (i, frame) in stack.frames.iter_mut().enumerate() {
        let e = crate::align::exposure::Exposure {
            gain: gains[stack.truth.plane_index[i]],
            offset: 0.0,
        };
        crate::align::exposure::ExposureLut::new(e, frame.format()).apply(frame);
    }
    stack.truth.gains = gains;
    Ok(())
}

/// When `inputs` is one folder written by `allfocus simulate` (it holds a
/// `truth.json`), its frame files and the ground truth of `truth.json` (not
/// the truth images: they are not frames, and reading them would only slow
/// the stacking down). Used by the command and the Python package alike.
pub fn simulated_stack(
    inputs: &[std::path::PathBuf],
) -> Result<Option<(Vec<std::path::PathBuf>, Truth)>> {
    let [dir] = inputs else { return Ok(None) };
    if !dir.is_dir() || !dir.join("truth.json").is_file() {
        return Ok(None);
    }
    let truth = Truth::load_json(dir)?;
    let n = truth.plane_z_um.len();
    let frames = (0..n).map(|i| dir.join(frame_file_name(i, n))).collect();
    Ok(Some((frames, truth)))
}

/// The file name of frame `i` of `n`: `frame_000.png`, … (zero-padded to at
/// least three digits, so natural and plain order agree with file order).
pub fn frame_file_name(i: usize, n: usize) -> String {
    let digits = n.saturating_sub(1).max(1).to_string().len().max(3);
    format!("frame_{i:0digits$}.png")
}

/// Writes a stack to `dir` (created if missing): `frame_000.png` … in file
/// order, `truth.json`, `truth_aif.png`, `truth_depth.tif`, `truth_mask.png`;
/// each file atomically (a temporary name, then a rename).
pub fn write_stack(stack: &SimStack, dir: impl AsRef<Path>) -> Result<()> {
    let dir = dir.as_ref();
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let n = stack.frames.len();
    stack.frames.par_iter().enumerate().try_for_each(|(i, f)| {
        let path = dir.join(frame_file_name(i, n));
        truth::write_atomic(&path, &truth::encode_png(f, &path)?)
    })?;
    stack.truth.write(dir)
}
