//! The focal sweep, paper B §2.1, Eq. (1)–(3): the piezo moves the objective
//! over SWING µm while the camera takes N = 30·FRAME frames, one per focal
//! plane, planes d = SWING/N apart (Eq. 2). Plane k lies at z = k·d above
//! plane 0, the convention of the stacker's `depth_um`.
//!
//! Up-sweeps take the planes in rising order, down-sweeps in falling order.
//! Lens vibration (§2.1: faster sweeps vibrate more) jitters each frame's
//! focal z by a Gaussian of `vibration_um` RMS; the stack still labels the
//! frame with its nominal plane, as the real system does. Frames are taken
//! `1/fps` s apart (1000 fps in §2.1), so objects with a velocity move during
//! the sweep (the ghosting of §3.1.3).

use super::rng::Rng;
use super::SimConfig;

/// Which way the focus travels during the sweep.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Direction {
    /// Plane 0 first (focal z rising).
    #[default]
    Up,
    /// Plane N−1 first (focal z falling).
    Down,
}

/// Velocities of the moving objects during a sweep, µm/s, (x, y, z).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct Motion {
    /// Fingers, needles and pipette (paper B §5.1: up to 100 µm/s).
    pub glass_um_s: [f64; 3],
    pub spheres_um_s: [f64; 3],
}

/// The schedule of one sweep, frame by frame in file order.
#[derive(Debug, Clone, PartialEq)]
pub struct Sweep {
    pub planes: usize,
    /// d = SWING/N (Eq. 2).
    pub plane_um: f64,
    /// Nominal plane of each frame.
    pub plane_index: Vec<usize>,
    /// Actual focal z of each frame (nominal plus vibration).
    pub focal_z_um: Vec<f64>,
    /// Time of each frame from the first, s.
    pub time_s: Vec<f64>,
    /// The time the ground truth describes: the middle of the sweep.
    pub truth_time_s: f64,
}

impl Sweep {
    /// z of the last plane, (N−1)·d.
    pub fn z_top(&self) -> f64 {
        (self.planes as f64 - 1.0) * self.plane_um
    }
}

/// The sweep a config describes (validated config).
pub fn schedule(cfg: &SimConfig) -> Sweep {
    let planes = cfg.planes();
    let plane_um = cfg.swing_um / planes as f64;
    let plane_index: Vec<usize> = match cfg.direction {
        Direction::Up => (0..planes).collect(),
        Direction::Down => (0..planes).rev().collect(),
    };
    let mut rng = Rng::stream(cfg.seed, &[0x71B]);
    let focal_z_um = plane_index
        .iter()
        .map(|&k| {
            let jitter = if cfg.vibration_um > 0.0 {
                cfg.vibration_um * rng.gauss() as f64
            } else {
                0.0
            };
            k as f64 * plane_um + jitter
        })
        .collect();
    let dt = 1.0 / cfg.fps;
    let time_s = (0..planes).map(|i| i as f64 * dt).collect();
    Sweep {
        planes,
        plane_um,
        plane_index,
        focal_z_um,
        time_s,
        truth_time_s: (planes as f64 - 1.0) / 2.0 * dt,
    }
}
