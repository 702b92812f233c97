//! The `allfocus` command's subcommands (binary only).

/// `println!` that ignores a closed stdout (`allfocus … | head`) rather than
/// panicking.
macro_rules! say {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        let _ = writeln!(std::io::stdout(), $($arg)*);
    }};
}

pub mod align;
pub mod batch;
pub mod bench;
pub mod demo_cmd;
pub mod eval;
pub mod info;
pub mod live;
pub mod locate;
pub mod pick;
pub mod setup;
pub mod simulate;
pub mod stack;
pub mod track;
pub mod verify;

use std::io::IsTerminal;
use std::time::{Duration, Instant};

use allfocus::Backend;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

/// `--backend` of `stack`, `demo` and `live`: the library's [`Backend`]
/// itself (`clap::ValueEnum` behind the `cli` feature).
pub use allfocus::Backend as BackendArg;

/// `--adapter NAME` of `stack`, `batch` and `bench`: the adapter the GPU
/// backends use for the rest of the process ([`allfocus::gpu::select_adapter`]).
pub fn select_adapter(name: Option<&str>) -> anyhow::Result<()> {
    if let Some(name) = name {
        let found = allfocus::gpu::select_adapter(name)?;
        log::info!("--adapter {name}: {found}");
    }
    Ok(())
}

/// `cpu` / `gpu` / `auto`, as in the JSON outputs.
pub fn backend_name(b: Backend) -> &'static str {
    match b {
        Backend::Auto => "auto",
        Backend::Cpu => "cpu",
        Backend::Gpu => "gpu",
    }
}

/// The error and its causes, "outer: inner", skipping a cause whose text the
/// message already holds (many errors print their source themselves).
pub fn message(e: &anyhow::Error) -> String {
    let mut out = String::new();
    for cause in e.chain() {
        let text = cause.to_string();
        if out.contains(&text) {
            continue;
        }
        if !out.is_empty() {
            out.push_str(": ");
        }
        out.push_str(&text);
    }
    out
}

/// Joins the lines of a message into one (wgpu errors span several).
pub fn one_line(s: &str) -> String {
    s.lines()
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .collect::<Vec<_>>()
        .join(" ")
}

/// A progress bar on stderr that appears only when stderr is a terminal and
/// the work has taken more than a second; cleared when dropped.
pub struct Progress {
    bar: Option<ProgressBar>,
    start: Instant,
    shown: bool,
}

impl Progress {
    pub fn new(len: usize, what: &str) -> Self {
        let bar = std::io::stderr().is_terminal().then(|| {
            let bar = ProgressBar::with_draw_target(Some(len as u64), ProgressDrawTarget::hidden());
            if let Ok(style) =
                ProgressStyle::with_template("{msg} {bar:40} {pos}/{len} [{elapsed}, {eta} left]")
            {
                bar.set_style(style);
            }
            bar.set_message(what.to_string());
            bar
        });
        Progress {
            bar,
            start: Instant::now(),
            shown: false,
        }
    }

    pub fn inc(&mut self) {
        if let Some(bar) = &self.bar {
            bar.inc(1);
            if !self.shown && self.start.elapsed() > Duration::from_secs(1) {
                bar.set_draw_target(ProgressDrawTarget::stderr());
                self.shown = true;
            }
        }
    }
}

impl Drop for Progress {
    fn drop(&mut self) {
        if let Some(bar) = &self.bar {
            bar.finish_and_clear();
        }
    }
}
