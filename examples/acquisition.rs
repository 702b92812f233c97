//! An acquisition loop on the real-time front end, with a simulated camera.
//!
//! A camera thread replays the simulator's sweeps (paper B §2.1: SWING 80 µm,
//! N = 30·FRAME planes, the piezo going up and down) at 1000 frames/s, each
//! frame tagged with its focal z, into a [`Pipeline`]; the main thread takes
//! the results, prints each sweep's latency (its last frame pushed → its
//! result ready) and, at the end, throughput and drop counts.
//!
//! ```text
//! cargo run --release --example acquisition -- [--seconds 5] [--fps 1000] [--size 512]
//!     [--frame 2] [--snapshots DIR] [--find-max-fps]
//! ```

use std::path::PathBuf;
use std::time::{Duration, Instant};

use allfocus::acquire::live::{self, CameraOptions, LiveOptions, Percentiles, SimCamera};
use allfocus::acquire::{Pipeline, Pushed};

struct Args {
    seconds: f64,
    fps: f64,
    size: u32,
    frame: u32,
    snapshots: Option<PathBuf>,
    find_max_fps: bool,
}

fn parse_args() -> Result<Args, String> {
    let mut a = Args {
        seconds: 5.0,
        fps: 1000.0,
        size: 512,
        frame: 2,
        snapshots: None,
        find_max_fps: false,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().ok_or(format!("{flag} needs a value"));
        let number = |v: String| v.parse::<f64>().map_err(|e| format!("{flag}: {e}"));
        match flag.as_str() {
            "--seconds" => a.seconds = number(value()?)?,
            "--fps" => a.fps = number(value()?)?,
            "--size" => a.size = number(value()?)? as u32,
            "--frame" => a.frame = number(value()?)? as u32,
            "--snapshots" => a.snapshots = Some(PathBuf::from(value()?)),
            "--find-max-fps" => a.find_max_fps = true,
            _ => return Err(format!("unknown argument {flag}")),
        }
    }
    Ok(a)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args = parse_args()?;
    let t = Instant::now();
    let camera = SimCamera::render(&CameraOptions {
        size: args.size,
        frame: args.frame,
        ..CameraOptions::default()
    })?;
    let stack = camera.stack_config();
    println!(
        "rendered an up- and a down-sweep: {}x{}, {} planes over {} µm, in {:.1} s",
        stack.width,
        stack.height,
        stack.planes,
        stack.swing_um,
        t.elapsed().as_secs_f64()
    );

    if args.find_max_fps {
        let opts = LiveOptions {
            fps: args.fps,
            seconds: args.seconds.min(3.0),
            ..LiveOptions::default()
        };
        let found = live::find_max_fps(&camera, &opts, 5)?;
        for t in &found.trials {
            println!(
                "  {:>7.0} frames/s: {} dropped{}",
                t.target_fps,
                t.dropped_frames,
                if t.sustained { "" } else { " (not sustained)" }
            );
        }
        println!(
            "highest rate sustained without drops: {:.0} frames/s",
            found.max_fps
        );
        return Ok(());
    }

    // The pipeline: CPU stacker, bins centred on the simulator's planes,
    // drop the oldest sweep if processing ever falls behind.
    let mut pipeline = Pipeline::new(camera.acquire_config())?;
    let results = pipeline.results();
    let total = (args.fps * args.seconds) as u64;
    let interval = Duration::from_secs_f64(1.0 / args.fps);
    if let Some(dir) = &args.snapshots {
        std::fs::create_dir_all(dir)?;
    }

    std::thread::scope(|scope| -> Result<(), Box<dyn std::error::Error>> {
        // The camera: one frame per interval, each pushed with its z.
        let camera_thread = scope.spawn(|| -> allfocus::Result<_> {
            let start = Instant::now();
            let mut push_us = Vec::with_capacity(total as usize);
            for i in 0..total {
                live::pace_until(start + interval.mul_f64(i as f64));
                let (frame, z_um) = camera.frame(i);
                let t = Instant::now();
                let outcome = pipeline.push(frame, z_um)?;
                push_us.push(t.elapsed().as_secs_f64() * 1e6);
                if outcome == Pushed::Dropped {
                    eprintln!("frame {i} dropped by back-pressure");
                }
            }
            let elapsed = start.elapsed().as_secs_f64();
            // Processes what is queued, emits the last partial sweep, joins.
            let stats = pipeline.shutdown()?;
            Ok((stats, push_us, elapsed))
        });

        // The consumer: one result per sweep.
        let mut latency_ms = Vec::new();
        let mut next_snapshot = Instant::now();
        let mut snapshots = 0;
        while let Ok(r) = results.recv() {
            let ms = r.latency().as_secs_f64() * 1e3;
            latency_ms.push(ms);
            println!(
                "sweep {:>4} {:<4} {:>2}/{} planes ({:?}), latency {:.2} ms",
                r.sweep,
                format!("{:?}", r.direction).to_lowercase(),
                r.result.planes_pushed,
                r.result.planes,
                r.end,
                ms
            );
            if let Some(dir) = &args.snapshots {
                if Instant::now() >= next_snapshot {
                    live::write_snapshot(dir, snapshots, &r)?;
                    snapshots += 1;
                    next_snapshot = Instant::now() + Duration::from_secs(1);
                }
            }
            results.recycle(r.result);
        }
        let (stats, mut push_us, elapsed) = camera_thread.join().expect("camera thread")?;
        let lat = Percentiles::of(&mut latency_ms[2.min(latency_ms.len())..].to_vec());
        let push = Percentiles::of(&mut push_us);
        println!(
            "{} frames in {:.2} s ({:.1} frames/s in), {} sweeps ({:.1} AIF/s)",
            stats.frames_in,
            elapsed,
            stats.frames_in as f64 / elapsed,
            stats.sweeps_out,
            stats.sweeps_out as f64 / elapsed
        );
        println!(
            "dropped by back-pressure: {} frames, {} sweeps; duplicates {} dropped, {} replaced; out of range {}",
            stats.dropped_frames,
            stats.sweeps_dropped,
            stats.duplicates_dropped,
            stats.duplicates_replaced,
            stats.out_of_range
        );
        println!(
            "latency (first 2 sweeps left out): p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms",
            lat.p50, lat.p99, lat.max
        );
        println!(
            "push: p50 {:.1} µs, p99 {:.1} µs, max {:.1} µs",
            push.p50, push.p99, push.max
        );
        if snapshots > 0 {
            println!("{snapshots} AIF/HEIGHT snapshots written");
        }
        Ok(())
    })
}
