//! `allfocus live --sim`: a simulated 1000 fps camera sweeping the focus up
//! and down (paper B §2.1) feeds the acquisition pipeline; prints latency
//! after each sweep's last frame, push time, throughput and drops, or finds
//! the highest input rate sustained without drops.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use allfocus::acquire::live::{self, CameraOptions, LiveOptions, LiveReport, SimCamera};
use allfocus::acquire::{BackPressure, Duplicates, MaxLatency, SweepResult};
use allfocus::align::table::AlignTable;
use anyhow::{bail, Context, Result};

use super::BackendArg;

/// `--policy`: what happens when processing falls behind the camera.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PolicyArg {
    /// `push` waits for a free buffer (the camera thread stalls).
    Block,
    /// Drop the oldest sweep in the ring; results stay whole.
    DropOldestSweep,
    /// Drop the frame being pushed.
    DropNewestFrame,
}

impl From<PolicyArg> for BackPressure {
    fn from(p: PolicyArg) -> Self {
        match p {
            PolicyArg::Block => BackPressure::Block,
            PolicyArg::DropOldestSweep => BackPressure::DropOldestSweep,
            PolicyArg::DropNewestFrame => BackPressure::DropNewestFrame,
        }
    }
}

/// `--duplicates`: frames on a plane already filled in their sweep.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum DuplicatesArg {
    /// Of two frames on one plane in a row, stack the sharper (each frame
    /// is held back by one).
    KeepSharper,
    /// Stack the first, drop later ones (lowest latency).
    KeepFirst,
}

impl From<DuplicatesArg> for Duplicates {
    fn from(d: DuplicatesArg) -> Self {
        match d {
            DuplicatesArg::KeepSharper => Duplicates::KeepSharper,
            DuplicatesArg::KeepFirst => Duplicates::KeepFirst,
        }
    }
}

#[derive(Debug, clap::Args)]
pub struct LiveArgs {
    /// Use the simulated camera (required: a real camera is fed through the
    /// library or its C ABI).
    #[arg(long)]
    pub sim: bool,
    /// How long the camera runs, s (per trial with --find-max-fps).
    #[arg(long, value_name = "S", default_value_t = 10.0)]
    pub seconds: f64,
    /// Camera frame rate, frames/s (the first trial with --find-max-fps).
    #[arg(long, value_name = "F", default_value_t = 1000.0)]
    pub fps: f64,
    /// Frame width and height, px.
    #[arg(long, value_name = "N", default_value_t = 512)]
    pub size: u32,
    /// FRAME of paper B Eq. (2)-(3): N = 30·FRAME planes per sweep.
    #[arg(long, default_value_t = 2)]
    pub frame: u32,
    /// SWING, µm.
    #[arg(long, value_name = "UM", default_value_t = 80.0)]
    pub swing: f64,
    /// RMS jitter of the focal z and its readback, µm.
    #[arg(long, value_name = "UM", default_value_t = 0.1)]
    pub vibration: f64,
    /// Extra frames on the end plane at each turnaround (duplicates).
    #[arg(long, value_name = "K", default_value_t = 0)]
    pub turnaround: usize,
    /// Seed of the simulated scene.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Focus breathing of the simulated objective: plane k's frame is scaled
    /// by (1 + PCT/100)^(k − N/2) about the centre, every sweep alike.
    #[arg(
        long,
        value_name = "PCT",
        default_value_t = 0.0,
        allow_hyphen_values = true
    )]
    pub sim_breathing: f64,
    /// Warp every frame by its plane's transform from this table (`allfocus
    /// align --calibrate`) before stacking; its N and frame size must match.
    #[arg(long, value_name = "FILE")]
    pub align_table: Option<PathBuf>,
    /// Back-pressure policy.
    #[arg(long, value_enum, default_value_t = PolicyArg::DropOldestSweep)]
    pub policy: PolicyArg,
    /// Duplicate policy.
    #[arg(long, value_enum, default_value_t = DuplicatesArg::KeepSharper)]
    pub duplicates: DuplicatesArg,
    /// Shed whole sweeps early, rather than deliver results later than MS
    /// after their sweep's last frame (default: two sweep periods at --fps;
    /// 0: no bound). Does not apply under --policy block.
    #[arg(long, value_name = "MS")]
    pub max_latency_ms: Option<f64>,
    /// Frame buffers in the ring (default: four sweeps, at most 64 MiB).
    #[arg(long, value_name = "FRAMES")]
    pub ring: Option<usize>,
    #[arg(long, value_enum, default_value_t = BackendArg::Cpu)]
    pub backend: BackendArg,
    /// Write the running AIF and HEIGHT as PNG snapshots into DIR.
    #[arg(long, value_name = "DIR")]
    pub snapshots: Option<PathBuf>,
    /// Seconds between snapshots.
    #[arg(long, value_name = "S", default_value_t = 1.0)]
    pub snapshot_every: f64,
    /// Find the highest input rate sustained without drops: trials of
    /// --seconds, doubling from --fps until one drops, then bisecting.
    #[arg(long)]
    pub find_max_fps: bool,
    /// Bisection steps of --find-max-fps.
    #[arg(long, default_value_t = 5)]
    pub refine: usize,
    /// Keep the stacker's batches whole even when the worker is idle (by
    /// default it works them off between frames, for latency).
    #[arg(long)]
    pub no_idle_flush: bool,
    /// Leave the camera thread at the normal priority (by default it asks for
    /// a real-time one, as acquisition software runs its camera callback;
    /// `realtime_camera` in the JSON says whether it was granted).
    #[arg(long)]
    pub no_realtime_camera: bool,
    /// Print exactly one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
}

pub fn run_live(args: &LiveArgs) -> Result<()> {
    if !args.sim {
        bail!("only the simulated camera is built in: pass --sim (a real camera feeds the library or its C ABI)");
    }
    let align_table = match &args.align_table {
        Some(p) => Some(Arc::new(
            AlignTable::load(p).with_context(|| format!("--align-table {}", p.display()))?,
        )),
        None => None,
    };
    let camera_opts = CameraOptions {
        size: args.size,
        frame: args.frame,
        swing_um: args.swing,
        seed: args.seed,
        vibration_um: args.vibration,
        turnaround: args.turnaround,
        breathing_pct: args.sim_breathing,
        ..CameraOptions::default()
    };
    let t = Instant::now();
    let camera = SimCamera::render(&camera_opts).context("rendering the simulated sweeps")?;
    let stack = camera.stack_config();
    if let (Some(t), Some(p)) = (&align_table, &args.align_table) {
        t.check(&stack)
            .with_context(|| format!("--align-table {}", p.display()))?;
    }
    if !args.json {
        eprintln!(
            "rendered an up- and a down-sweep of {}x{}, {} planes over {} µm in {:.1} s",
            stack.width,
            stack.height,
            stack.planes,
            stack.swing_um,
            t.elapsed().as_secs_f64()
        );
    }
    let max_latency = match args.max_latency_ms {
        None => MaxLatency::TwoSweeps,
        Some(ms) => MaxLatency::from_ms(ms).context("--max-latency-ms")?,
    };
    if args.max_latency_ms.is_some() && args.policy == PolicyArg::Block {
        eprintln!("note: --max-latency-ms does not apply under --policy block (the camera stalls)");
    }
    let opts = LiveOptions {
        max_latency,
        fps: args.fps,
        seconds: args.seconds,
        backend: args.backend,
        back_pressure: args.policy.into(),
        duplicates: args.duplicates.into(),
        ring_frames: args.ring,
        snapshots: args.snapshots.clone(),
        snapshot_every_s: args.snapshot_every,
        idle_flush: !args.no_idle_flush,
        realtime_camera: !args.no_realtime_camera,
        align_table,
        ..LiveOptions::default()
    };
    if args.find_max_fps {
        let found = live::find_max_fps(&camera, &opts, args.refine)?;
        if args.json {
            say!("{}", serde_json::to_string(&found)?);
        } else {
            for t in &found.trials {
                say!(
                    "{:>8.0} frames/s asked, {:>8.1} pushed, {:>6} dropped, p99 latency {:>6.2} ms: {}",
                    t.target_fps,
                    t.input_fps,
                    t.dropped_frames,
                    t.latency_p99_ms,
                    if t.sustained { "sustained" } else { "not sustained" }
                );
            }
            say!(
                "highest rate sustained without drops: {:.0} frames/s ({}x{}, {} planes, {} s trials)",
                found.max_fps,
                found.width,
                found.height,
                found.planes,
                found.trial_seconds
            );
        }
        return Ok(());
    }

    let mut second = Second::new();
    let json = args.json;
    let report = live::run(&camera, &opts, |r| {
        if !json {
            second.add(r);
        }
    })?;
    if json {
        say!("{}", serde_json::to_string(&report)?);
    } else {
        print_summary(&report);
    }
    Ok(())
}

/// One line per second of acquisition.
struct Second {
    start: Instant,
    sweeps: u64,
    worst_ms: f64,
    sum_ms: f64,
    incomplete: u64,
}

impl Second {
    fn new() -> Self {
        Second {
            start: Instant::now(),
            sweeps: 0,
            worst_ms: 0.0,
            sum_ms: 0.0,
            incomplete: 0,
        }
    }

    fn add(&mut self, r: &SweepResult) {
        let ms = r.latency().as_secs_f64() * 1e3;
        self.sweeps += 1;
        self.sum_ms += ms;
        self.worst_ms = self.worst_ms.max(ms);
        self.incomplete += u64::from(!r.is_complete());
        if self.start.elapsed().as_secs_f64() >= 1.0 {
            say!(
                "sweep {:>6}: {:>3} sweeps in the last second, latency mean {:.2} ms, max {:.2} ms, {} with missing planes",
                r.sweep,
                self.sweeps,
                self.sum_ms / self.sweeps as f64,
                self.worst_ms,
                self.incomplete
            );
            *self = Second::new();
        }
    }
}

fn print_summary(r: &LiveReport) {
    say!(
        "input {:.1} frames/s (asked {}), {} frames, {} sweeps ({:.1} AIF/s), {} frames stacked/s",
        r.input_fps,
        r.target_fps,
        r.frames,
        r.sweeps,
        r.sweeps_per_s,
        r.stacked_fps.round()
    );
    say!(
        "dropped frames: {} (sweeps dropped {}, of them shed {}, results dropped {}, late camera frames {})",
        r.dropped_frames,
        r.stats.sweeps_dropped,
        r.shed_sweeps,
        r.stats.results_dropped,
        r.late_frames
    );
    match r.max_latency_ms {
        Some(ms) => say!("latency bound: {ms:.1} ms (sweeps predicted later are shed)"),
        None => say!("latency bound: none"),
    }
    say!(
        "latency after a sweep's last frame: p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms ({} warm-up sweeps left out)",
        r.latency_ms.p50,
        r.latency_ms.p99,
        r.latency_ms.max,
        r.warmup_sweeps
    );
    if r.aligned {
        say!("frames warped by the alignment table before stacking");
    }
    say!(
        "push: p50 {:.1} µs, p99 {:.1} µs, max {:.1} µs; ring high water {} of {}; camera thread {}",
        r.push_us.p50,
        r.push_us.p99,
        r.push_us.max,
        r.stats.ring_high_water,
        r.ring_frames,
        if r.realtime_camera {
            "real-time (SCHED_FIFO)"
        } else {
            "at normal priority"
        }
    );
    if !r.snapshots.is_empty() {
        say!("{} snapshots written", r.snapshots.len());
    }
}
