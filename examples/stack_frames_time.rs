//! The Rust library's time for the Python figure (docs/python.md): the
//! `stack` pipeline ([`allfocus::pipeline::stack_frames`], default options)
//! on frames in memory, the median of repeated runs.
//!
//! ```sh
//! cargo run --release --example stack_frames_time -- 30 512 15
//! ```
//! (planes, frame side, runs). The frames are those of
//! `allfocus.simulate("surface", 1, width=side, height=side)`'s first
//! `planes` frames, as python/bench/figure.py times them.

use std::time::Instant;

use allfocus::pipeline::{stack_frames, Frames, InputInfo, StackOptions};
use allfocus::sim::{self, Scene, SimConfig};
use allfocus::Backend;

fn main() -> allfocus::Result<()> {
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .map(|a| a.parse().expect("planes side runs"))
        .collect();
    let (planes, side, runs) = match args.as_slice() {
        [p, s, r] => (*p, *s, *r),
        _ => (30, 512, 15),
    };
    let mut c = SimConfig::for_scene(Scene::Surface);
    c.width = side as u32;
    c.height = side as u32;
    c.frame = 1;
    let mut frames = sim::render(&c)?.frames;
    frames.truncate(planes);
    let opts = StackOptions {
        backend: Backend::Cpu,
        ..StackOptions::default()
    };
    // The peak resident size of one run above the resident size before it
    // (Linux: /proc/self/clear_refs resets the peak).
    let status = |key: &str| -> Option<u64> {
        let s = std::fs::read_to_string("/proc/self/status").ok()?;
        let line = s.lines().find(|l| l.starts_with(key))?;
        Some(line.split_whitespace().nth(1)?.parse::<u64>().ok()? * 1024)
    };
    let _ = std::fs::write("/proc/self/clear_refs", "5");
    let before = status("VmRSS:");
    std::hint::black_box(stack_frames(
        Frames::Owned(&frames),
        InputInfo::default(),
        &opts,
    )?);
    if let (Some(b), Some(a)) = (before, status("VmHWM:")) {
        println!("peak growth of one run: {} bytes", a.saturating_sub(b));
    }
    let mut times = Vec::new();
    for _ in 0..runs {
        let t = Instant::now();
        let s = stack_frames(Frames::Owned(&frames), InputInfo::default(), &opts)?;
        times.push(t.elapsed().as_secs_f64());
        std::hint::black_box(s);
    }
    times.sort_by(f64::total_cmp);
    println!(
        "rust stack_frames {planes}x{side}x{side}: median {:.2} ms (min {:.2}, {runs} runs)",
        times[runs / 2] * 1e3,
        times[0] * 1e3
    );
    Ok(())
}
