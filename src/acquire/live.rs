//! A simulated 1000 fps camera for the acquisition example and `allfocus
//! live --sim`, and the measurements made with it.
//!
//! [`SimCamera`] renders one up-sweep and one down-sweep of the simulator
//! ([`crate::sim`], paper B §2.1: SWING 80 µm, N = 30·FRAME planes, lens
//! vibration jittering each frame's focal z) once, up front, then
//! [`run`] replays them alternately — up, down, up, … — from a camera thread
//! at the frame interval, each frame tagged with its focal z as a focus
//! drive's readback would be, into a [`Pipeline`]. The pacer sleeps to within
//! 60 µs of each frame's deadline and spins the rest, so it costs the CPU
//! little. Deadlines are absolute: a late frame does not delay the next ones.
//! With [`CameraOptions::breathing_pct`] the camera's frames breathe (the
//! same per-plane scale every sweep), for an alignment table
//! ([`LiveOptions::align_table`]) to correct.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use serde::Serialize;

use super::{AcquireConfig, BackPressure, Duplicates, MaxLatency, Pipeline, Stats, SweepResult};
use crate::align::table::AlignTable;
use crate::error::{Error, Result};
use crate::frame::Frame;
use crate::sim::{self, Direction, Scene, SimConfig};
use crate::stack::{Backend, StackConfig};

/// What the simulated camera shows.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraOptions {
    /// Frame width and height, px.
    pub size: u32,
    /// FRAME of paper B Eq. (2)–(3): N = 30·FRAME planes per sweep.
    pub frame: u32,
    /// SWING, µm.
    pub swing_um: f64,
    pub scene: Scene,
    pub seed: u64,
    /// RMS jitter of the focal z (and of its readback), µm.
    pub vibration_um: f64,
    /// Extra frames at each turnaround, on the end plane (they exercise the
    /// duplicate policy); 0 for none.
    pub turnaround: usize,
    /// Focus breathing, %: plane k's frame is scaled by
    /// `(1 + pct/100)^(k − N/2)` about the image centre
    /// ([`sim::plane_motion`], as `allfocus simulate --breathing`); 0 for none.
    pub breathing_pct: f64,
}

impl Default for CameraOptions {
    fn default() -> Self {
        CameraOptions {
            size: 512,
            frame: 2,
            swing_um: 80.0,
            scene: Scene::Surface,
            seed: 1,
            vibration_um: 0.1,
            turnaround: 0,
            breathing_pct: 0.0,
        }
    }
}

/// Prerendered sweeps and their z tags.
pub struct SimCamera {
    stack: StackConfig,
    /// Per direction (up, down): frames in acquisition order, z tags.
    sweeps: [(Vec<Frame>, Vec<f32>); 2],
    turnaround: usize,
}

impl SimCamera {
    /// Renders an up-sweep and a down-sweep (seconds at 512², once).
    pub fn render(opts: &CameraOptions) -> Result<Self> {
        if !(opts.breathing_pct.is_finite() && opts.breathing_pct.abs() <= 10.0) {
            return Err(Error::InvalidParameter(format!(
                "breathing {} % is outside ±10 %",
                opts.breathing_pct
            )));
        }
        let render = |direction| -> Result<(Vec<Frame>, Vec<f32>, StackConfig)> {
            let cfg = SimConfig {
                scene: opts.scene,
                seed: opts.seed,
                width: opts.size,
                height: opts.size,
                swing_um: opts.swing_um,
                frame: opts.frame,
                vibration_um: opts.vibration_um,
                direction,
                ..SimConfig::default()
            };
            let mut stack = sim::render(&cfg)?;
            if opts.breathing_pct != 0.0 {
                sim::apply_motion(&mut stack, opts.breathing_pct, 0.0, 0.0)?;
            }
            let z = stack.truth.plane_z_um.iter().map(|&z| z as f32).collect();
            let config = stack.stack_config();
            Ok((stack.frames, z, config))
        };
        let (up, up_z, stack) = render(Direction::Up)?;
        let (down, down_z, _) = render(Direction::Down)?;
        Ok(SimCamera {
            stack,
            sweeps: [(up, up_z), (down, down_z)],
            turnaround: opts.turnaround,
        })
    }

    /// The stacker configuration of the frames.
    pub fn stack_config(&self) -> StackConfig {
        self.stack
    }

    /// A pipeline configuration for this camera: the simulator puts plane k
    /// at z = k·d, so the bins are centred there (`z0 = −d/2`).
    pub fn acquire_config(&self) -> AcquireConfig {
        let mut c = AcquireConfig::new(self.stack);
        c.z0_um = -self.stack.plane_um() / 2.0;
        c
    }

    /// Frames per one-way sweep, turnaround included.
    pub fn frames_per_sweep(&self) -> usize {
        self.stack.planes + self.turnaround
    }

    /// Frame `i` of the endless up, down, up, … sequence and its z tag.
    pub fn frame(&self, i: u64) -> (&Frame, f32) {
        let per = self.frames_per_sweep() as u64;
        let (frames, z) = &self.sweeps[((i / per) % 2) as usize];
        let (m, n) = ((i % per) as usize, frames.len());
        if m < n {
            return (&frames[m], z[m]);
        }
        // Turnaround frames repeat the end plane's image, a little beyond it
        // (still inside its bin).
        let direction = if z[n - 1] >= z[0] { 1.0 } else { -1.0 };
        let overshoot = (m + 1 - n) as f32 * 0.05 * self.stack.plane_um();
        (&frames[n - 1], z[n - 1] + direction * overshoot)
    }
}

/// Puts the calling thread in the real-time FIFO class at a low real-time
/// priority (10 of 1–99), as acquisition software runs a camera callback.
/// Returns whether it was granted; it needs CAP_SYS_NICE (or root) on Linux
/// and is never granted elsewhere. The thread only copies and then sleeps, so
/// it takes a few per cent of a core; the kernel's real-time throttling
/// (95 % of each second by default) bounds it in any case.
pub fn raise_to_realtime() -> bool {
    #[cfg(target_os = "linux")]
    {
        let param = libc::sched_param { sched_priority: 10 };
        // SAFETY: `param` is a valid sched_param; pid 0 is the calling thread.
        unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) == 0 }
    }
    #[cfg(not(target_os = "linux"))]
    {
        false
    }
}

/// Sleeps until shortly before `deadline`, then spins.
pub fn pace_until(deadline: Instant) {
    const SPIN: Duration = Duration::from_micros(60);
    loop {
        let now = Instant::now();
        if now >= deadline {
            return;
        }
        let left = deadline - now;
        if left > SPIN {
            std::thread::sleep(left - SPIN);
        } else {
            std::hint::spin_loop();
        }
    }
}

/// How to run the simulated acquisition.
#[derive(Debug, Clone, PartialEq)]
pub struct LiveOptions {
    /// Camera frame rate, frames/s.
    pub fps: f64,
    /// How long the camera runs, s.
    pub seconds: f64,
    pub backend: Backend,
    pub back_pressure: BackPressure,
    pub duplicates: Duplicates,
    /// Ring size; `None` for the pipeline's default (four sweeps, at most
    /// 64 MiB).
    pub ring_frames: Option<usize>,
    /// Sweeps left out of the latency figures at the start (the first
    /// results allocate their buffers).
    pub warmup_sweeps: usize,
    /// Where to write AIF/HEIGHT PNG snapshots, if anywhere.
    pub snapshots: Option<PathBuf>,
    /// Seconds between snapshots.
    pub snapshot_every_s: f64,
    /// [`crate::acquire::AcquireConfig::idle_flush`].
    pub idle_flush: bool,
    /// Run the camera thread at a real-time priority ([`raise_to_realtime`]),
    /// as an acquisition app runs its camera callback, so that the stacker's
    /// threads never preempt a `push` half-way. Only up to 5000 frames/s:
    /// above, the pacer would spin most of each interval at that priority.
    pub realtime_camera: bool,
    /// [`crate::acquire::AcquireConfig::align_table`].
    pub align_table: Option<Arc<AlignTable>>,
    /// [`crate::acquire::AcquireConfig::max_latency`]; the default
    /// [`MaxLatency::TwoSweeps`] is two sweep periods at `fps` from the
    /// first frame on (the camera's rate is known here).
    pub max_latency: MaxLatency,
}

impl Default for LiveOptions {
    fn default() -> Self {
        LiveOptions {
            fps: 1000.0,
            seconds: 10.0,
            backend: Backend::Cpu,
            back_pressure: BackPressure::DropOldestSweep,
            duplicates: Duplicates::KeepSharper,
            ring_frames: None,
            warmup_sweeps: 2,
            idle_flush: true,
            realtime_camera: true,
            snapshots: None,
            snapshot_every_s: 1.0,
            align_table: None,
            max_latency: MaxLatency::TwoSweeps,
        }
    }
}

/// p50, p99 and max of a set of samples.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Percentiles {
    pub p50: f64,
    pub p99: f64,
    pub max: f64,
    pub mean: f64,
}

impl Percentiles {
    /// Nearest-rank percentiles; zeros for no samples.
    pub fn of(samples: &mut [f64]) -> Self {
        if samples.is_empty() {
            return Percentiles::default();
        }
        samples.sort_by(f64::total_cmp);
        let at = |q: f64| samples[((samples.len() - 1) as f64 * q).round() as usize];
        Percentiles {
            p50: at(0.5),
            p99: at(0.99),
            max: samples[samples.len() - 1],
            mean: samples.iter().sum::<f64>() / samples.len() as f64,
        }
    }
}

/// What a simulated acquisition measured (the JSON of `allfocus live`).
#[derive(Debug, Clone, Serialize)]
pub struct LiveReport {
    /// Frames pushed per second, as achieved by the camera thread.
    pub input_fps: f64,
    /// The rate asked for.
    pub target_fps: f64,
    /// Frames pushed.
    pub frames: u64,
    /// Results received.
    pub sweeps: u64,
    /// Frames dropped by back-pressure or shed with their sweep.
    pub dropped_frames: u64,
    /// Sweeps shed to keep every result within `max_latency_ms` (also in
    /// `stats.sweeps_dropped`).
    pub shed_sweeps: u64,
    /// The latency bound that applied, ms (`None`: no bound, or
    /// [`BackPressure::Block`]).
    pub max_latency_ms: Option<f64>,
    /// From a sweep's last frame pushed to its result ready, ms (warm-up
    /// sweeps left out).
    pub latency_ms: Percentiles,
    /// Time spent in `push`, µs.
    pub push_us: Percentiles,
    /// Results per second.
    pub sweeps_per_s: f64,
    /// Frames stacked per second.
    pub stacked_fps: f64,
    /// Frames the camera thread pushed more than one frame interval late.
    pub late_frames: u64,
    pub warmup_sweeps: usize,
    pub width: u32,
    pub height: u32,
    pub planes: usize,
    pub swing_um: f32,
    pub backend: String,
    pub back_pressure: BackPressure,
    pub duplicates: Duplicates,
    pub idle_flush: bool,
    /// Whether frames were warped by an alignment table before stacking.
    pub aligned: bool,
    /// Whether the camera thread ran at a real-time priority (asked for and
    /// granted: it needs CAP_SYS_NICE or root on Linux).
    pub realtime_camera: bool,
    pub ring_frames: usize,
    /// Wall time of the run, s.
    pub seconds: f64,
    pub snapshots: Vec<PathBuf>,
    pub stats: Stats,
}

/// Runs the simulated camera into a pipeline for `opts.seconds`, calling
/// `on_result` on the consumer (calling) thread with every result.
pub fn run(
    camera: &SimCamera,
    opts: &LiveOptions,
    mut on_result: impl FnMut(&SweepResult),
) -> Result<LiveReport> {
    if !(opts.fps.is_finite() && opts.fps > 0.0 && opts.fps <= 1e6) {
        return Err(Error::InvalidParameter(format!(
            "fps {} is outside (0, 1e6]",
            opts.fps
        )));
    }
    if !(opts.seconds.is_finite() && opts.seconds > 0.0 && opts.seconds <= 86400.0) {
        return Err(Error::InvalidParameter(format!(
            "seconds {} is outside (0, 86400]",
            opts.seconds
        )));
    }
    let mut config = camera.acquire_config();
    config.backend = opts.backend;
    config.back_pressure = opts.back_pressure;
    config.duplicates = opts.duplicates;
    config.idle_flush = opts.idle_flush;
    config.align_table = opts.align_table.clone();
    if let Some(n) = opts.ring_frames {
        config.ring_frames = n;
    }
    config.max_latency = match opts.max_latency {
        MaxLatency::TwoSweeps => {
            MaxLatency::Within(2 * interval_of(opts.fps).mul_f64(camera.frames_per_sweep() as f64))
        }
        m => m,
    };
    let max_latency_ms = match (config.max_latency, config.back_pressure) {
        (_, BackPressure::Block) => None,
        (m, _) => m.bound(None).map(|d| d.as_secs_f64() * 1e3),
    };
    let ring_frames = config.ring_frames;
    let pipeline = Pipeline::new(config)?;
    let backend = format!("{:?}", opts.backend).to_lowercase();
    let results = pipeline.results();
    let total = (opts.fps * opts.seconds).round().max(1.0) as u64;
    let interval = interval_of(opts.fps);
    if let Some(dir) = &opts.snapshots {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    }

    std::thread::scope(|scope| {
        let camera_thread = scope.spawn(move || -> Result<(Stats, Vec<f64>, u64, f64, bool)> {
            // Above this rate the pacer spins most of each interval, and a
            // real-time thread that spins takes a core from the stacker.
            const MAX_REALTIME_FPS: f64 = 5000.0;
            let realtime =
                opts.realtime_camera && opts.fps <= MAX_REALTIME_FPS && raise_to_realtime();
            let mut pipeline = pipeline;
            let mut push_us = Vec::with_capacity(total as usize);
            let mut late = 0;
            // A little time for the worker to start before the first frame.
            let start = Instant::now() + Duration::from_millis(5);
            for i in 0..total {
                let deadline = start + interval.mul_f64(i as f64);
                pace_until(deadline);
                let (frame, z) = camera.frame(i);
                let t = Instant::now();
                pipeline.push(frame, z)?;
                push_us.push(t.elapsed().as_secs_f64() * 1e6);
                if t.saturating_duration_since(deadline) > interval {
                    late += 1;
                }
            }
            let elapsed = start.elapsed().as_secs_f64();
            let stats = pipeline.shutdown()?;
            Ok((stats, push_us, late, elapsed, realtime))
        });

        let mut latency_ms = Vec::new();
        let mut snapshots = Vec::new();
        let mut next_snapshot = Instant::now();
        let mut received = 0u64;
        let mut snapshot_error = None;
        while let Ok(r) = results.recv() {
            received += 1;
            if received as usize > opts.warmup_sweeps {
                latency_ms.push(r.latency().as_secs_f64() * 1e3);
            }
            on_result(&r);
            if let Some(dir) = &opts.snapshots {
                if Instant::now() >= next_snapshot && snapshot_error.is_none() {
                    match write_snapshot(dir, snapshots.len() / 2, &r) {
                        Ok(paths) => snapshots.extend(paths),
                        Err(e) => snapshot_error = Some(e),
                    }
                    next_snapshot = Instant::now() + Duration::from_secs_f64(opts.snapshot_every_s);
                }
            }
            results.recycle(r.result);
        }
        let (stats, mut push_us, late_frames, elapsed, realtime_camera) =
            camera_thread
                .join()
                .map_err(|_| Error::Stopped("the camera thread panicked".into()))??;
        if let Some(e) = snapshot_error {
            return Err(e);
        }
        let frames = stats.frames_in;
        Ok(LiveReport {
            input_fps: frames as f64 / elapsed,
            target_fps: opts.fps,
            frames,
            sweeps: received,
            dropped_frames: stats.dropped_frames,
            shed_sweeps: stats.shed_sweeps,
            max_latency_ms,
            latency_ms: Percentiles::of(&mut latency_ms),
            push_us: Percentiles::of(&mut push_us),
            sweeps_per_s: received as f64 / elapsed,
            stacked_fps: stats.frames_stacked as f64 / elapsed,
            late_frames,
            warmup_sweeps: opts.warmup_sweeps,
            width: camera.stack.width,
            height: camera.stack.height,
            planes: camera.stack.planes,
            swing_um: camera.stack.swing_um,
            backend,
            back_pressure: opts.back_pressure,
            duplicates: opts.duplicates,
            idle_flush: opts.idle_flush,
            aligned: opts.align_table.is_some(),
            realtime_camera,
            ring_frames,
            seconds: elapsed,
            snapshots,
            stats,
        })
    })
}

/// The camera's frame interval at `fps` (checked by [`run`]).
fn interval_of(fps: f64) -> Duration {
    Duration::from_secs_f64(1.0 / fps)
}

/// Writes `aif_NNN.png` and `height_NNN.png` into `dir`.
pub fn write_snapshot(dir: &Path, n: usize, r: &SweepResult) -> Result<Vec<PathBuf>> {
    let aif = dir.join(format!("aif_{n:03}.png"));
    crate::io::write_png(&aif, &r.result.aif)?;
    let height = dir.join(format!("height_{n:03}.png"));
    let map = Frame::gray8(r.result.width, r.result.height, r.result.height_map.clone())?;
    crate::io::write_png(&height, &map)?;
    Ok(vec![aif, height])
}

/// One trial of [`find_max_fps`].
#[derive(Debug, Clone, Serialize)]
pub struct Trial {
    pub target_fps: f64,
    pub input_fps: f64,
    pub dropped_frames: u64,
    pub latency_p50_ms: f64,
    pub latency_p99_ms: f64,
    pub push_p99_us: f64,
    /// Most frames waiting in the ring at once.
    pub ring_high_water: u64,
    pub ring_frames: usize,
    pub sustained: bool,
}

/// The highest input rate sustained without drops.
#[derive(Debug, Clone, Serialize)]
pub struct MaxFps {
    /// The highest rate of a sustained trial, frames/s.
    pub max_fps: f64,
    pub width: u32,
    pub height: u32,
    pub planes: usize,
    pub trial_seconds: f64,
    pub trials: Vec<Trial>,
}

/// Searches for the highest camera rate at which a run of `opts.seconds`
/// drops no frame (under [`BackPressure::DropNewestFrame`], so any overload
/// shows as a drop) and the camera thread keeps within 2 % of the rate:
/// doubles from `opts.fps` until a trial fails (or halves until one
/// succeeds), then bisects `refine` times. Unless `opts.ring_frames` says
/// otherwise, trials use a ring of one sweep (N frames, at least 16), so a
/// trial of S seconds at F frames/s catches any processing deficit above
/// N/(S·F) of the rate.
pub fn find_max_fps(camera: &SimCamera, opts: &LiveOptions, refine: usize) -> Result<MaxFps> {
    let mut trials = Vec::new();
    let ring = opts.ring_frames.unwrap_or(camera.stack.planes.max(16));
    let mut trial = |fps: f64| -> Result<bool> {
        let o = LiveOptions {
            fps,
            back_pressure: BackPressure::DropNewestFrame,
            ring_frames: Some(ring),
            snapshots: None,
            ..opts.clone()
        };
        let r = run(camera, &o, |_| {})?;
        let sustained = r.dropped_frames == 0 && r.input_fps >= 0.98 * fps;
        trials.push(Trial {
            target_fps: fps,
            input_fps: r.input_fps,
            dropped_frames: r.dropped_frames,
            latency_p50_ms: r.latency_ms.p50,
            latency_p99_ms: r.latency_ms.p99,
            push_p99_us: r.push_us.p99,
            ring_high_water: r.stats.ring_high_water,
            ring_frames: ring,
            sustained,
        });
        Ok(sustained)
    };
    let (mut good, mut bad) = (0.0f64, f64::INFINITY);
    let mut fps = opts.fps;
    loop {
        if trial(fps)? {
            good = fps;
            if bad.is_finite() || fps >= 1e5 {
                break;
            }
            fps *= 2.0;
        } else {
            bad = fps;
            if good > 0.0 || fps <= 10.0 {
                break;
            }
            fps /= 2.0;
        }
    }
    if bad.is_finite() && good > 0.0 {
        for _ in 0..refine {
            let mid = ((good + bad) / 2.0).round();
            if mid <= good || mid >= bad {
                break;
            }
            if trial(mid)? {
                good = mid;
            } else {
                bad = mid;
            }
        }
    }
    Ok(MaxFps {
        max_fps: good,
        width: camera.stack.width,
        height: camera.stack.height,
        planes: camera.stack.planes,
        trial_seconds: opts.seconds,
        trials,
    })
}
