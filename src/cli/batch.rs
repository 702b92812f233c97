//! `allfocus batch`: offline stacking of many focal stacks (sub-folders or
//! multi-page TIFFs under a ROOT, or a manifest), several at once, each
//! through the `stack` pipeline. Resumable (`--resume`), sliceable for job
//! arrays (`--shard I/N`, `--merge`), and interruptible (Ctrl-C finishes the
//! stacks in flight). One row per stack goes into `batch.json` and
//! `batch.csv`. docs/batch.md is the user's guide.

mod discover;
mod report;
mod resume;
mod signal;

use std::fs;
use std::io::IsTerminal;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{mpsc, Arc};
use std::time::{Duration, Instant};

use allfocus::gpu::{GpuContext, GpuOptions};
use allfocus::{Backend, StackConfig, StackResult, Stacker};
use anyhow::{bail, Context, Result};
use indicatif::{ProgressBar, ProgressStyle};

use self::discover::StackSpec;
use self::report::{BatchParameters, BatchReport, Counts, Row, ShardInfo, Status};
use super::stack::{check_options, stack_to_dir_with, Pipeline, StackFlags, StackOptions};
use super::{backend_name, one_line};

#[derive(Debug, clap::Args)]
pub struct BatchArgs {
    /// A ROOT folder (each sub-folder of images and each multi-page TIFF under
    /// it is one stack) or a manifest file listing stacks. With --merge: the
    /// batch reports to merge, or folders holding batch.shard-*.json files.
    #[arg(value_name = "ROOT|MANIFEST", required = true)]
    pub inputs: Vec<PathBuf>,
    /// Output folder: one sub-folder per stack, named by its path under ROOT,
    /// and batch.json / batch.csv.
    #[arg(long, short, value_name = "DIR")]
    pub out: PathBuf,
    /// Stacks in flight at once [default: twice the number of cores].
    #[arg(long, short = 'j', value_name = "N")]
    pub jobs: Option<usize>,
    #[command(flatten)]
    pub flags: StackFlags,
    /// Skip stacks whose outputs are complete and up to date.
    #[arg(long)]
    pub resume: bool,
    /// Take only the stacks whose position in name order is I modulo N
    /// (I in 0..=N: 0-based and 1-based job array indices both work).
    #[arg(long, value_name = "I/N", value_parser = parse_shard)]
    pub shard: Option<ShardInfo>,
    /// Merge shard reports into DIR/batch.json and DIR/batch.csv.
    #[arg(long, conflicts_with_all = ["resume", "shard", "jobs"])]
    pub merge: bool,
}

/// `I/N` with N ≥ 1 and 0 ≤ I ≤ N.
fn parse_shard(s: &str) -> std::result::Result<ShardInfo, String> {
    let bad = || format!("expected I/N with 0 <= I <= N and N >= 1, got {s:?}");
    let (i, n) = s.split_once('/').ok_or_else(bad)?;
    let index: usize = i.trim().parse().map_err(|_| bad())?;
    let count: usize = n.trim().parse().map_err(|_| bad())?;
    if count == 0 || index > count {
        return Err(bad());
    }
    Ok(ShardInfo { index, count })
}

/// Whether the stack at `position` (in name order) belongs to `shard`.
fn in_shard(shard: Option<ShardInfo>, position: usize) -> bool {
    shard.is_none_or(|s| position % s.count == s.index % s.count)
}

pub fn run(args: BatchArgs) -> Result<()> {
    if args.merge {
        return run_merge(&args);
    }
    let [root] = args.inputs.as_slice() else {
        bail!("give one ROOT folder or manifest (several only with --merge)");
    };
    let start = Instant::now();
    let opts = args.flags.options();
    check_options(&opts, &args.out)?;
    // Twice the cores: a stack encoding its outputs on its worker's thread,
    // or waiting for its next frames, then leaves the compute pool to the
    // others (200 × 30 × 512² on 2 cores: 5.95–6.36 s with 4 jobs against
    // 6.67–6.94 s with 2; docs/batch.md).
    let jobs = args
        .jobs
        .unwrap_or_else(|| 2 * rayon::current_num_threads());
    if jobs == 0 {
        bail!("--jobs must be at least 1");
    }
    let all = discover::find_stacks(root, &args.out)?;
    let batch_stacks = all.len();
    let stacks: Vec<StackSpec> = all
        .into_iter()
        .enumerate()
        .filter(|(i, _)| in_shard(args.shard, *i))
        .map(|(_, s)| s)
        .collect();
    fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let engine = Engine::choose(opts.backend)?;
    let stop = Arc::new(AtomicBool::new(false));
    signal::on_interrupt(stop.clone());

    let pool = StackerPool::new(jobs);
    let make = |config: StackConfig| match pool.take(&config) {
        Some((stacker, result)) => Ok((stacker, Some(result))),
        None => Ok((engine.stacker(config)?, None)),
    };
    let ctx = Ctx {
        out: &args.out,
        opts: opts.clone(),
        resume: args.resume,
        pool: &pool,
        pipeline: Pipeline {
            progress: false,
            window: Some(decode_window(jobs)),
            stacker: Some(&make),
            backend_reason: Some(&engine.reason),
            serial_encode: true,
            sync: true,
            announce: false,
        },
    };
    let rows = run_stacks(&stacks, &ctx, jobs, &stop);
    let counts = Counts::of(&rows);
    let report = BatchReport {
        version: 1,
        input: root.display().to_string(),
        out: args.out.display().to_string(),
        shard: args.shard,
        batch_stacks,
        jobs,
        backend: backend_name(engine.backend).to_string(),
        adapter: engine.adapter.clone(),
        backend_reason: engine.reason.clone(),
        parameters: BatchParameters {
            measure: opts.measure,
            dispersion_radius: opts.focus.dispersion_radius,
            area_radius: opts.focus.area_radius,
            swing_um: opts.swing_um,
            descending: opts.descending,
        },
        resume: args.resume,
        interrupted: counts.not_run > 0,
        wall_s: start.elapsed().as_secs_f64(),
        counts,
        merged_from: Vec::new(),
        stacks: rows,
    };
    finish(&args.out, &report::report_stem(args.shard), &report)
}

fn run_merge(args: &BatchArgs) -> Result<()> {
    let report = report::merge(&args.inputs, &args.out)?;
    fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    finish(&args.out, "batch", &report)
}

/// Writes the report, prints the table and turns the outcome into the exit
/// status: an error when any stack failed or did not run.
fn finish(out: &Path, stem: &str, report: &BatchReport) -> Result<()> {
    let files = report::write_report(out, stem, report)?;
    print_table(report);
    for f in &files {
        say!("wrote {}", f.display());
    }
    let c = report.counts;
    if c.not_run > 0 {
        bail!(
            "interrupted: {} of {} stacks not run{}; rerun with --resume to finish",
            c.not_run,
            c.total,
            if c.failed > 0 {
                format!(", {} failed", c.failed)
            } else {
                String::new()
            }
        );
    }
    if c.failed > 0 {
        bail!(
            "{} of {} stacks failed (see {})",
            c.failed,
            c.total,
            files[0].display()
        );
    }
    Ok(())
}

/// Frames each stack decodes ahead: the pool's threads shared by the jobs,
/// at least 2, so that memory is bounded by the stacks in flight.
fn decode_window(jobs: usize) -> usize {
    (2 * rayon::current_num_threads()).div_ceil(jobs).max(2)
}

/// The backend, chosen once for the whole batch (one adapter probe, one GPU
/// context shared by the stacks in flight).
struct Engine {
    backend: Backend,
    gpu: Option<Arc<GpuContext>>,
    adapter: Option<String>,
    reason: String,
}

impl Engine {
    fn choose(backend: Backend) -> Result<Engine> {
        let cpu = |reason: String| Engine {
            backend: Backend::Cpu,
            gpu: None,
            adapter: None,
            reason,
        };
        let gpu = |ctx: Arc<GpuContext>, reason: &str| Engine {
            backend: Backend::Gpu,
            adapter: Some(ctx.adapter_name()),
            gpu: Some(ctx),
            reason: reason.to_string(),
        };
        Ok(match backend {
            Backend::Cpu => cpu("requested".into()),
            Backend::Gpu => gpu(allfocus::gpu::shared_context()?, "requested"),
            Backend::Auto => match allfocus::gpu::auto_context() {
                Ok(ctx) => gpu(ctx, "auto: hardware GPU found"),
                Err(reason) => cpu(reason),
            },
        })
    }

    fn stacker(&self, config: StackConfig) -> allfocus::Result<Stacker> {
        match &self.gpu {
            Some(ctx) => Stacker::with_gpu(config, ctx.clone(), GpuOptions::default()),
            None => Stacker::new(config, Backend::Cpu),
        }
    }
}

/// Stackers of finished stacks and their results, kept for the next stacks
/// of the same configuration: they keep their buffers (sweep state, frame
/// batches, outputs), so a stack of a batch allocates and zeroes none of
/// them (12 MB at 512²; 6 % of the batch's CPU time). At most one per stack
/// in flight.
struct StackerPool {
    free: std::sync::Mutex<Vec<(Stacker, StackResult)>>,
    cap: usize,
}

impl StackerPool {
    fn new(cap: usize) -> Self {
        StackerPool {
            free: Default::default(),
            cap,
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Vec<(Stacker, StackResult)>> {
        self.free.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// A kept stacker made for `config`, and its last result, if any. When
    /// there is none, the kept ones of other configurations go: a new
    /// stacker is about to be made, and memory stays that of the stacks in
    /// flight.
    fn take(&self, config: &StackConfig) -> Option<(Stacker, StackResult)> {
        let mut free = self.lock();
        match free.iter().rposition(|(s, _)| s.config() == config) {
            Some(at) => Some(free.swap_remove(at)),
            None => {
                free.clear();
                None
            }
        }
    }

    /// Keeps a stacker whose sweep finished; the oldest goes when full.
    fn put(&self, kept: (Stacker, StackResult)) {
        let mut free = self.lock();
        if free.len() >= self.cap {
            free.remove(0);
        }
        free.push(kept);
    }
}

/// What every stack of the run shares.
struct Ctx<'a> {
    out: &'a Path,
    opts: StackOptions,
    resume: bool,
    pool: &'a StackerPool,
    pipeline: Pipeline<'a>,
}

/// Runs the stacks on `jobs` worker threads, which take the next stack in
/// name order until none is left or `stop` is set. Decode and compute run on
/// the one rayon pool (a thread per core), so the stacks in flight overlap
/// without oversubscribing the cores; each worker encodes its own outputs,
/// so that waiting for the disk never idles a core. Rows of stacks never
/// started are `not_run`.
fn run_stacks(stacks: &[StackSpec], ctx: &Ctx, jobs: usize, stop: &AtomicBool) -> Vec<Row> {
    let n = stacks.len();
    let next = AtomicUsize::new(0);
    let mut rows: Vec<Option<Row>> = vec![None; n];
    let progress = BatchProgress::new(n);
    std::thread::scope(|scope| {
        let (tx, rx) = mpsc::channel::<(usize, Row)>();
        for _ in 0..jobs.min(n) {
            let (tx, next) = (tx.clone(), &next);
            scope.spawn(move || {
                while !stop.load(Ordering::SeqCst) {
                    let i = next.fetch_add(1, Ordering::SeqCst);
                    if i >= n || tx.send((i, run_guarded(&stacks[i], ctx))).is_err() {
                        break;
                    }
                }
            });
        }
        drop(tx);
        let mut told = false;
        loop {
            match rx.recv_timeout(Duration::from_millis(200)) {
                Ok((i, row)) => {
                    progress.done(&row);
                    rows[i] = Some(row);
                }
                Err(mpsc::RecvTimeoutError::Timeout) => {}
                Err(mpsc::RecvTimeoutError::Disconnected) => break,
            }
            if !told && stop.load(Ordering::SeqCst) {
                progress
                    .line("interrupted: finishing the stacks in flight (Ctrl-C again to abort)");
                told = true;
            }
        }
    });
    rows.into_iter()
        .zip(stacks)
        .map(|(row, s)| {
            row.unwrap_or_else(|| {
                Row::new(&s.name, &s.input, &ctx.out.join(&s.rel), Status::NotRun)
            })
        })
        .collect()
}

/// [`run_one`], with a panic recorded as the stack's failure.
fn run_guarded(spec: &StackSpec, ctx: &Ctx) -> Row {
    catch_unwind(AssertUnwindSafe(|| run_one(spec, ctx))).unwrap_or_else(|panic| {
        let what = panic
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| panic.downcast_ref::<String>().cloned())
            .unwrap_or_default();
        let mut row = Row::new(
            &spec.name,
            &spec.input,
            &ctx.out.join(&spec.rel),
            Status::Failed,
        );
        row.error = Some(format!("internal error (panic): {what}"));
        row
    })
}

/// Stacks one stack into `OUT/NAME` (or skips it, with `--resume`).
fn run_one(spec: &StackSpec, ctx: &Ctx) -> Row {
    let out = ctx.out.join(&spec.rel);
    resume::remove_stale_temps(&out);
    let mut row = Row::new(&spec.name, &spec.input, &out, Status::Ok);
    // A z-stack's metadata (ImageJ, OME-TIFF) gives its SWING unless one was
    // given: a setting of this stack, for --resume too.
    let opts = match allfocus::io::metadata_swing_um(&spec.inputs) {
        Ok(Some(swing)) if ctx.opts.swing_um.is_none() => {
            let mut o = ctx.opts.clone();
            o.swing_um = Some(swing);
            std::borrow::Cow::Owned(o)
        }
        _ => std::borrow::Cow::Borrowed(&ctx.opts),
    };
    if ctx.resume {
        if let Some(prior) = resume::up_to_date(spec, &out, &opts) {
            row.status = Status::Skipped;
            row.planes = Some(prior.planes);
            row.width = Some(prior.width);
            row.height = Some(prior.height);
            return row;
        }
    }
    let start = Instant::now();
    match stack_to_dir_with(&spec.inputs, &out, &opts, &ctx.pipeline) {
        Ok(done) => {
            let s = &done.summary;
            row.planes = Some(s.planes);
            row.width = Some(s.width);
            row.height = Some(s.height);
            row.decode_s = Some(s.timings.decode_s);
            row.compute_s = Some(s.timings.compute_s);
            row.encode_s = Some(s.timings.encode_s);
            row.total_s = Some(s.timings.total_s);
            row.skipped = s.skipped.clone();
            ctx.pool.put(done.into_parts());
        }
        Err(e) => {
            row.status = Status::Failed;
            row.total_s = Some(start.elapsed().as_secs_f64());
            row.error = Some(one_line(&super::message(&e)));
        }
    }
    row
}

/// One progress bar for the batch, on stderr when it is a terminal; a
/// `failed: NAME: error` line per failed stack either way.
struct BatchProgress {
    bar: Option<ProgressBar>,
    failed: std::cell::Cell<usize>,
}

impl BatchProgress {
    fn new(len: usize) -> Self {
        let bar = std::io::stderr().is_terminal().then(|| {
            let bar = ProgressBar::new(len as u64);
            if let Ok(style) =
                ProgressStyle::with_template("{msg} {bar:40} {pos}/{len} [{elapsed}, {eta} left]")
            {
                bar.set_style(style);
            }
            bar.set_message("batch");
            bar
        });
        BatchProgress {
            bar,
            failed: Default::default(),
        }
    }

    fn line(&self, text: &str) {
        match &self.bar {
            Some(bar) => bar.suspend(|| eprintln!("{text}")),
            None => eprintln!("{text}"),
        }
    }

    fn done(&self, row: &Row) {
        if let Some(bar) = &self.bar {
            bar.inc(1);
        }
        if row.status == Status::Failed {
            let error = row.error.as_deref().unwrap_or("unknown error");
            self.line(&format!("failed: {}: {error}", row.name));
            self.failed.set(self.failed.get() + 1);
            if let Some(bar) = &self.bar {
                bar.set_message(format!("batch ({} failed)", self.failed.get()));
            }
        }
    }
}

impl Drop for BatchProgress {
    fn drop(&mut self) {
        if let Some(bar) = &self.bar {
            bar.finish_and_clear();
        }
    }
}

/// The table printed at the end: stacks, planes and summed timings per status,
/// then the failed stacks.
fn print_table(r: &BatchReport) {
    let c = r.counts;
    let shard = r
        .shard
        .map(|s| format!(" (shard {}/{} of {})", s.index, s.count, r.batch_stacks))
        .unwrap_or_default();
    say!(
        "batch: {} stacks{shard} in {:.3} s on {}{}, {} jobs",
        c.total,
        r.wall_s,
        r.backend,
        r.adapter
            .as_deref()
            .map(|a| format!(" [{a}]"))
            .unwrap_or_default(),
        r.jobs
    );
    say!(
        "{:<8} {:>7} {:>8} {:>10} {:>10} {:>10} {:>10}",
        "status",
        "stacks",
        "planes",
        "decode_s",
        "compute_s",
        "encode_s",
        "total_s"
    );
    for status in [Status::Ok, Status::Skipped, Status::Failed, Status::NotRun] {
        let rows: Vec<&Row> = r.stacks.iter().filter(|x| x.status == status).collect();
        // Sums of the rows that have the value; blank where none has.
        let sum = |f: fn(&Row) -> Option<f64>| -> String {
            let v: Vec<f64> = rows.iter().filter_map(|x| f(x)).collect();
            if v.is_empty() {
                String::new()
            } else {
                format!("{:.3}", v.iter().sum::<f64>())
            }
        };
        say!(
            "{:<8} {:>7} {:>8} {:>10} {:>10} {:>10} {:>10}",
            status.as_str(),
            rows.len(),
            rows.iter().filter_map(|x| x.planes).sum::<usize>(),
            sum(|x| x.decode_s),
            sum(|x| x.compute_s),
            sum(|x| x.encode_s),
            sum(|x| x.total_s)
        );
    }
    if c.failed > 0 {
        say!("failed stacks:");
        for row in r.stacks.iter().filter(|x| x.status == Status::Failed) {
            say!("  {}: {}", row.name, row.error.as_deref().unwrap_or(""));
        }
    }
    for row in r.stacks.iter().filter(|x| !x.skipped.is_empty()) {
        say!(
            "{}: skipped {} file{} not in its numbered series: {}",
            row.name,
            row.skipped.len(),
            if row.skipped.len() == 1 { "" } else { "s" },
            row.skipped_names().join(", ")
        );
    }
}
