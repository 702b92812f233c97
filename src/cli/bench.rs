//! `allfocus bench`: steady-state sweep throughput per backend on synthetic
//! frames generated before any timing. Each backend runs one warm-up sweep,
//! then sweeps (push N frames + finish) until `--min-time` has passed; the
//! median sweep time is reported.

use std::time::{Duration, Instant};

use allfocus::{Backend, FocusParams, Frame, PixelFormat, StackConfig, StackResult, Stacker};
use anyhow::Result;
use serde::Serialize;

use super::stack::format_name;
use allfocus::sim::DemoScene;

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum BenchBackend {
    Cpu,
    Gpu,
    /// cpu, then gpu.
    All,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum FormatArg {
    Gray8,
    Gray16,
    Rgb8,
}

impl From<FormatArg> for PixelFormat {
    fn from(f: FormatArg) -> PixelFormat {
        match f {
            FormatArg::Gray8 => PixelFormat::Gray8,
            FormatArg::Gray16 => PixelFormat::Gray16,
            FormatArg::Rgb8 => PixelFormat::Rgb8,
        }
    }
}

#[derive(Debug, clap::Args)]
pub struct BenchArgs {
    /// Frame width and height, px.
    #[arg(long, default_value_t = 512)]
    pub size: u32,
    /// Planes per sweep (N).
    #[arg(long, default_value_t = 30)]
    pub planes: usize,
    #[arg(long, value_enum, default_value_t = BenchBackend::All)]
    pub backend: BenchBackend,
    #[arg(long, value_enum, default_value_t = FormatArg::Gray8)]
    pub format: FormatArg,
    #[arg(long, short = 'r', value_name = "R", default_value_t = 1)]
    pub dispersion_radius: u32,
    /// Area radius a; the default 2 is paper A's 5×5 area, the setting the
    /// throughput figures in docs/performance.md are quoted at.
    #[arg(long, short = 'a', value_name = "A", default_value_t = 2)]
    pub area_radius: u32,
    /// Least time spent in timed sweeps per backend, seconds.
    #[arg(long, value_name = "S", default_value_t = 2.0)]
    pub min_time: f64,
    /// Print one JSON object on stdout instead of a table.
    #[arg(long)]
    pub json: bool,
    /// The GPU adapter: one whose name holds NAME, case-insensitively
    /// (`allfocus info` lists them).
    #[arg(long, value_name = "NAME")]
    pub adapter: Option<String>,
}

#[derive(Debug, Serialize)]
struct BenchResult {
    backend: &'static str,
    adapter: Option<String>,
    width: u32,
    height: u32,
    planes: usize,
    format: PixelFormat,
    #[serde(skip_serializing_if = "Option::is_none")]
    frames_per_s: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    ns_per_pixel: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    median_sweep_s: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    sweeps: Option<usize>,
    #[serde(skip_serializing_if = "Option::is_none")]
    error: Option<String>,
}

#[derive(Serialize)]
struct Report {
    results: Vec<BenchResult>,
}

pub fn run(args: BenchArgs) -> Result<()> {
    if !(args.min_time.is_finite() && args.min_time >= 0.0) {
        anyhow::bail!(
            "--min-time must be a number of seconds ≥ 0, got {}",
            args.min_time
        );
    }
    let format = PixelFormat::from(args.format);
    let config =
        StackConfig::new(args.size, args.size, format, args.planes).with_focus(FocusParams {
            dispersion_radius: args.dispersion_radius,
            area_radius: args.area_radius,
        });
    config.validate()?;
    let scene = DemoScene::new(args.size, args.size, args.planes, config.swing_um, 1);
    // At most 30 distinct frames, reused round the sweep, so that the bench's
    // own memory does not grow with N (the stacker's does not either).
    let distinct: Vec<usize> = (0..args.planes)
        .step_by(args.planes.div_ceil(30).max(1))
        .collect();
    let frames = distinct
        .iter()
        .map(|&k| scene.render(k, format))
        .collect::<allfocus::Result<Vec<_>>>()?;
    drop(scene);

    let backends: &[Backend] = match args.backend {
        BenchBackend::Cpu => &[Backend::Cpu],
        BenchBackend::Gpu => &[Backend::Gpu],
        BenchBackend::All => &[Backend::Cpu, Backend::Gpu],
    };
    let min_time = Duration::from_secs_f64(args.min_time);
    let mut results = Vec::new();
    for &backend in backends {
        let mut r = BenchResult {
            backend: super::backend_name(backend),
            adapter: None,
            width: args.size,
            height: args.size,
            planes: args.planes,
            format,
            frames_per_s: None,
            ns_per_pixel: None,
            median_sweep_s: None,
            sweeps: None,
            error: None,
        };
        match bench_backend(config, backend, &frames, min_time) {
            Ok((adapter, median, sweeps)) => {
                let secs = median.as_secs_f64();
                r.adapter = adapter;
                r.frames_per_s = Some(args.planes as f64 / secs);
                r.ns_per_pixel = Some(secs * 1e9 / (config.pixels() as f64 * args.planes as f64));
                r.median_sweep_s = Some(secs);
                r.sweeps = Some(sweeps);
            }
            // The GPU may be missing or fail: say so and go on.
            Err(e) if backend == Backend::Gpu => {
                let e = super::one_line(&e.to_string());
                eprintln!("skipping gpu: {e}");
                r.error = Some(e);
            }
            Err(e) => return Err(e.into()),
        }
        if !args.json {
            print_row(&r);
        }
        results.push(r);
    }
    if args.json {
        say!("{}", serde_json::to_string(&Report { results })?);
    }
    Ok(())
}

fn print_row(r: &BenchResult) {
    let (Some(fps), Some(ns), Some(sweep), Some(n)) =
        (r.frames_per_s, r.ns_per_pixel, r.median_sweep_s, r.sweeps)
    else {
        return;
    };
    say!(
        "{:<4} {}x{}x{} {}: median sweep {:.3} ms, {:.0} frames/s, {:.3} ns/px ({n} sweeps){}",
        r.backend,
        r.width,
        r.height,
        r.planes,
        format_name(r.format),
        sweep * 1e3,
        fps,
        ns,
        r.adapter
            .as_deref()
            .map(|a| format!(" on {a}"))
            .unwrap_or_default()
    );
}

/// One sweep: every frame pushed in plane order, then finish.
fn sweep(
    stacker: &mut Stacker,
    frames: &[Frame],
    out: &mut Option<StackResult>,
) -> allfocus::Result<Duration> {
    let planes = stacker.config().planes;
    let t = Instant::now();
    for k in 0..planes {
        // Plane k shows the distinct frame nearest it (frames[k·F/N]).
        stacker.push(&frames[k * frames.len() / planes], k)?;
    }
    match out {
        // A real-time loop keeps its result buffers; so does the bench.
        Some(r) => stacker.finish_into(r)?,
        None => *out = Some(stacker.finish()?),
    }
    Ok(t.elapsed())
}

/// (adapter, median sweep time, timed sweeps) of one backend.
fn bench_backend(
    config: StackConfig,
    backend: Backend,
    frames: &[Frame],
    min_time: Duration,
) -> allfocus::Result<(Option<String>, Duration, usize)> {
    let mut stacker = Stacker::new(config, backend)?;
    let mut out = None;
    sweep(&mut stacker, frames, &mut out)?;
    let mut times = Vec::new();
    let mut spent = Duration::ZERO;
    while times.len() < 3 || (spent < min_time && times.len() < 100_000) {
        let t = sweep(&mut stacker, frames, &mut out)?;
        spent += t;
        times.push(t);
    }
    times.sort();
    let median = times[times.len() / 2];
    Ok((stacker.backend().adapter.clone(), median, times.len()))
}
