//! `allfocus simulate`: renders a focal stack of a simulated scene with its
//! ground truth (frames, `truth.json`, `truth_aif.png`, `truth_depth.tif`).

use std::path::PathBuf;
use std::time::Instant;

use allfocus::sim::{self, Direction, Scene, SimConfig};
use anyhow::{bail, Context, Result};

#[derive(Debug, clap::Args)]
pub struct SimulateArgs {
    /// surface, microhand, spheres, needles (paper A's layout) or occlusion
    /// (a near plate over a flat specimen: the halo test).
    #[arg(long, default_value = "surface")]
    pub scene: Scene,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// SWING in µm (paper B §2.1); default 80 (240 for needles).
    #[arg(long, value_name = "UM")]
    pub swing: Option<f64>,
    /// FRAME: the sweep has 30·FRAME planes (paper B Eq. 2); default 2 (8 for needles).
    #[arg(long, value_name = "F")]
    pub frame: Option<u32>,
    /// Frame size, WxH.
    #[arg(long, value_name = "WxH", default_value = "512x512")]
    pub size: String,
    /// Camera bit depth: 8, 12 or 16 (12 and 16 are written as 16-bit PNG).
    #[arg(long, value_name = "B", default_value_t = 8)]
    pub bit_depth: u8,
    /// up or down: the order of the frames in the files.
    #[arg(long, default_value = "up")]
    pub direction: Direction,
    /// RMS jitter of each frame's focal plane (lens vibration), µm.
    #[arg(long, value_name = "UM", default_value_t = 0.0)]
    pub vibration: f64,
    /// Diameter of the microhand scene's sphere, µm (default: seeded, 20–96).
    #[arg(long, value_name = "UM")]
    pub sphere_diameter: Option<f64>,
    /// Adds a micropipette.
    #[arg(long)]
    pub pipette: bool,
    /// Renders without shot and read noise.
    #[arg(long)]
    pub no_noise: bool,
    /// Focus breathing: each plane's frame is scaled by this much (%) against
    /// the one below, about the image centre (the middle plane is the truth's).
    #[arg(
        long,
        value_name = "PCT",
        default_value_t = 0.0,
        allow_hyphen_values = true
    )]
    pub breathing: f64,
    /// Drift: each plane's frame shifts by this many px in x (half in y).
    #[arg(
        long,
        value_name = "PX",
        default_value_t = 0.0,
        allow_hyphen_values = true
    )]
    pub drift: f64,
    /// Each plane's frame turns by this many degrees against the one below.
    #[arg(
        long,
        value_name = "DEG",
        default_value_t = 0.0,
        allow_hyphen_values = true
    )]
    pub rotation: f64,
    /// Flicker: each plane's frame is brightened by a random gain within
    /// ±PCT % (seeded; the middle plane keeps its brightness).
    #[arg(long, value_name = "PCT", default_value_t = 0.0)]
    pub flicker: f64,
    #[arg(long, short, value_name = "DIR")]
    pub out: PathBuf,
}

/// Parses `WxH`.
pub fn parse_size(s: &str) -> Result<(u32, u32)> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .with_context(|| format!("size {s:?} is not WxH"))?;
    let w: u32 = w
        .trim()
        .parse()
        .with_context(|| format!("size {s:?}: bad width"))?;
    let h: u32 = h
        .trim()
        .parse()
        .with_context(|| format!("size {s:?}: bad height"))?;
    if w == 0 || h == 0 {
        bail!("size {s:?} must be at least 1x1");
    }
    Ok((w, h))
}

/// The simulator settings `args` ask for.
pub fn config(args: &SimulateArgs) -> Result<SimConfig> {
    let (width, height) = parse_size(&args.size)?;
    let mut c = SimConfig::for_scene(args.scene);
    c.seed = args.seed;
    c.width = width;
    c.height = height;
    if let Some(s) = args.swing {
        c.swing_um = s;
    }
    if let Some(f) = args.frame {
        c.frame = f;
    }
    c.bit_depth = args.bit_depth;
    c.direction = args.direction;
    c.vibration_um = args.vibration;
    c.sphere_diameter_um = args.sphere_diameter;
    c.pipette = args.pipette;
    c.noise = !args.no_noise;
    c.validate()?;
    Ok(c)
}

pub fn run(args: SimulateArgs) -> Result<()> {
    let cfg = config(&args)?;
    let t = Instant::now();
    let mut stack = sim::render(&cfg)?;
    for (name, v, limit) in [
        ("--breathing", args.breathing, 10.0),
        ("--drift", args.drift, 100.0),
        ("--rotation", args.rotation, 10.0),
        ("--flicker", args.flicker, 50.0),
    ] {
        if !(v.is_finite() && v.abs() <= limit) {
            bail!("{name} must be within ±{limit}, got {v}");
        }
    }
    if args.flicker != 0.0 {
        sim::apply_flicker(&mut stack, args.flicker.abs(), cfg.seed)?;
    }
    if args.breathing != 0.0 || args.drift != 0.0 || args.rotation != 0.0 {
        sim::apply_motion(&mut stack, args.breathing, args.drift, args.rotation)?;
    }
    let render_s = t.elapsed().as_secs_f64();
    sim::write_stack(&stack, &args.out)?;
    say!(
        "simulated {} scene: {} frames of {}x{} ({}-bit), SWING {} µm, {:.3} µm per plane, {} sweep, in {render_s:.2} s",
        cfg.scene.name(),
        stack.frames.len(),
        cfg.width,
        cfg.height,
        cfg.bit_depth,
        cfg.swing_um,
        cfg.plane_um(),
        match cfg.direction {
            Direction::Up => "up",
            Direction::Down => "down (stack with --descending)",
        },
    );
    say!(
        "wrote {}: {} … {}, truth.json, truth_aif.png, truth_depth.tif, truth_mask.png",
        args.out.display(),
        sim::frame_file_name(0, stack.frames.len()),
        sim::frame_file_name(stack.frames.len() - 1, stack.frames.len()),
    );
    Ok(())
}
