//! The `allfocus` command: stack focal sweeps into All-In-Focus images and
//! depth maps, benchmark the backends, list GPU adapters, run the demo.
//!
//! Every failure ends with exactly one `error: …` line on stderr and a
//! non-zero exit status.

mod cli;

/// The command-line tool allocates through jemalloc (x86-64 Linux only:
/// jemalloc is built for the build machine's page size, and arm64 kernels
/// run 4, 16 or 64 KiB pages; the library leaves the allocator to its
/// embedder). A `stack` process allocates a few large buffers (the stacker's
/// state, its batches, the decoded frames, the outputs) and frees some of
/// them along the way: glibc's `malloc` maps each allocation above 128 KiB on
/// its own and unmaps it when freed, and every unmap of touched memory stops
/// both cores for a TLB flush, the next allocation faulting fresh pages in
/// again; jemalloc keeps freed extents for reuse. A single `stack` of 30 ×
/// 512² frames after an idle moment: 43 ms with glibc, 35 ms with jemalloc
/// (docs/performance.md). Transparent huge pages are left to the system's
/// setting (`thp:default`): forced on (`thp:always`) they halved the page
/// faults and sped up back-to-back runs, but on a VM whose host reclaims free
/// 2 MiB blocks each huge page then faulted in in 8 ms, and a lone run took
/// 76 ms. One arena (`narenas:1`) rather than one per thread keeps the
/// footprint small; the process allocates little, so the arena's lock is not
/// contended. `_RJEM_MALLOC_CONF` overrides these options at run time
/// (`thp:always` for long runs: `bench`, `batch`, `live`).
#[cfg(all(feature = "jemalloc", target_os = "linux", target_arch = "x86_64"))]
#[global_allocator]
static ALLOCATOR: tikv_jemallocator::Jemalloc = tikv_jemallocator::Jemalloc;

/// jemalloc's compiled-in options (`malloc_conf`, read before `main`; the
/// environment's `_RJEM_MALLOC_CONF` is read after it and overrides it).
#[cfg(all(feature = "jemalloc", target_os = "linux", target_arch = "x86_64"))]
#[export_name = "_rjem_malloc_conf"]
static JEMALLOC_CONF: JemallocConf = JemallocConf(c"narenas:1".as_ptr());

/// A C string pointer jemalloc reads as `const char *malloc_conf`.
#[cfg(all(feature = "jemalloc", target_os = "linux", target_arch = "x86_64"))]
#[repr(transparent)]
struct JemallocConf(*const std::ffi::c_char);

// SAFETY: the pointer is to a string literal, immutable for the whole run.
#[cfg(all(feature = "jemalloc", target_os = "linux", target_arch = "x86_64"))]
unsafe impl Sync for JemallocConf {}

use std::process::ExitCode;

use clap::{Parser, Subcommand};

#[derive(Debug, Parser)]
#[command(
    name = "allfocus",
    version,
    about = "Real-time All-In-Focus imaging and HEIGHT maps from focal stacks, on wgpu and a fast CPU path"
)]
struct Cli {
    /// Log progress on stderr (info level; RUST_LOG overrides).
    #[arg(long, short, global = true)]
    verbose: bool,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Stack one sweep into aif, height, index, depth, confidence and summary.json.
    Stack(cli::stack::StackArgs),
    /// Align frames to a reference plane (focus breathing, drift, rotation): aligned frames and align.json, or with --calibrate a per-plane table for live --align-table.
    Align(cli::align::AlignArgs),
    /// Stack many sweeps (sub-folders, multi-page TIFFs or a manifest) in parallel; resumable, shardable.
    Batch(cli::batch::BatchArgs),
    /// Measure steady-state sweep throughput per backend on synthetic frames.
    Bench(cli::bench::BenchArgs),
    /// List the adapters wgpu sees and which one `--backend auto` picks.
    Info(cli::info::InfoArgs),
    /// Render a synthetic sweep, stack it and write everything to a folder.
    Demo(cli::demo_cmd::DemoArgs),
    /// Feed a simulated 1000 fps camera through the real-time front end.
    Live(cli::live::LiveArgs),
    /// Run automated pick-and-place trials on the simulated rig (paper B §4.3, Table 3).
    Pick(cli::pick::PickArgs),
    /// Render a simulated focal stack with its ground truth.
    Simulate(cli::simulate::SimulateArgs),
    /// Paper A's automated initial setup (FAM fine adjustment, Jacobian calibration) on the simulated rig.
    Setup(cli::setup::SetupArgs),
    /// Score a stack result against a simulated stack's ground truth.
    Eval(cli::eval::EvalArgs),
    /// Locate finger tips, needles, a pipette and microspheres in 3D from one sweep.
    Locate(cli::locate::LocateArgs),
    /// Track a simulated micro hand sweep after sweep (LTPM in a predicted window).
    Track(cli::track::TrackArgs),
    /// Cross-check the GPU against the CPU on your frames or random stacks, on one adapter or all.
    Verify(cli::verify::VerifyArgs),
}

fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) => return usage_error(e),
    };
    // Other crates (wgpu) stay quiet unless asked: a failure must read as
    // exactly one `error:` line.
    let filter = if cli.verbose {
        "warn,allfocus=info"
    } else {
        "allfocus=warn"
    };
    ensure_runtime_dir();
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or(filter))
        .format_timestamp(None)
        .init();
    // `--adapter NAME`: the adapter of the GPU backends, for the whole process.
    let adapter = match &cli.command {
        Command::Stack(args) => args.flags.adapter.as_deref(),
        Command::Batch(args) => args.flags.adapter.as_deref(),
        Command::Bench(args) => args.adapter.as_deref(),
        _ => None,
    };
    let selected = cli::select_adapter(adapter);
    let result = match cli.command {
        _ if selected.is_err() => selected,
        Command::Stack(args) => cli::stack::run(args),
        Command::Align(args) => cli::align::run(args),
        Command::Batch(args) => cli::batch::run(args),
        Command::Bench(args) => cli::bench::run(args),
        Command::Info(args) => cli::info::run(args),
        Command::Demo(args) => cli::demo_cmd::run(args),
        Command::Live(args) => cli::live::run_live(&args),
        Command::Pick(args) => cli::pick::run(args),
        Command::Simulate(args) => cli::simulate::run(args),
        Command::Eval(args) => cli::eval::run(args),
        Command::Setup(args) => cli::setup::run(args),
        Command::Locate(args) => cli::locate::run(args),
        Command::Track(args) => cli::track::run(args),
        Command::Verify(args) => cli::verify::run(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", cli::one_line(&cli::message(&e)));
            ExitCode::FAILURE
        }
    }
}

/// Help and version go to stdout as usual; a usage error becomes one line.
fn usage_error(e: clap::Error) -> ExitCode {
    use clap::error::ErrorKind;
    if !e.use_stderr() || e.kind() == ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand {
        e.exit();
    }
    let text = e.render().to_string();
    let first = text.split("\n\n").next().unwrap_or_default();
    let line = cli::one_line(first);
    let line = line.strip_prefix("error: ").unwrap_or(&line);
    eprintln!("error: {line} (see --help)");
    ExitCode::from(2)
}

/// Mesa's Vulkan drivers print "XDG_RUNTIME_DIR is invalid or not set" when
/// that variable is missing (headless servers, containers). Where it is, this
/// points it at `$TMPDIR/allfocus-xdg-UID`, a 0700 directory of the user's
/// own, so that stderr carries only allfocus's own lines. The directory is
/// kept: one per user, however many runs (a directory per run was left behind
/// by every run that was killed). One that someone else made, or that is a
/// link or open to others, is not used. (Linux only: Mesa's Vulkan drivers
/// are what prints the warning.)
#[cfg(target_os = "linux")]
fn ensure_runtime_dir() {
    use std::os::unix::fs::{DirBuilderExt, MetadataExt, PermissionsExt};
    if std::env::var_os("XDG_RUNTIME_DIR").is_some() {
        return;
    }
    // SAFETY: getuid has no preconditions and cannot fail.
    let uid = unsafe { libc::getuid() };
    let dir = std::env::temp_dir().join(format!("allfocus-xdg-{uid}"));
    let _ = std::fs::DirBuilder::new().mode(0o700).create(&dir);
    let Ok(meta) = std::fs::symlink_metadata(&dir) else {
        return;
    };
    if meta.is_dir() && meta.uid() == uid && meta.permissions().mode() & 0o777 == 0o700 {
        // Still single-threaded here: nothing else reads the environment.
        std::env::set_var("XDG_RUNTIME_DIR", &dir);
    }
}

#[cfg(not(target_os = "linux"))]
fn ensure_runtime_dir() {}
