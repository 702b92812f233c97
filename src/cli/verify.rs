//! `allfocus verify`: the GPU against the CPU on the user's frames or random
//! and simulated stacks, on one adapter or all (docs/verify.md). The cases,
//! the comparison and the reports are the library's (`allfocus::verify`).

use std::path::PathBuf;
use std::sync::Arc;

use allfocus::gpu::{list_adapters, select_adapter, shared_context, GpuContext};
use allfocus::verify::{
    frame_cases, random_case, AdapterReport, Case, Options, RandomSpec, Report, Status, Verifier,
};
use anyhow::{bail, Context, Result};

use super::bench::FormatArg;

#[derive(Debug, clap::Args)]
pub struct VerifyArgs {
    /// Frames of one sweep (files, folders, a multi-page TIFF), as `stack` takes them.
    pub inputs: Vec<PathBuf>,
    /// The GPU adapter: one whose name holds NAME (`allfocus info` lists
    /// them), or `all` for every one.
    #[arg(long, value_name = "NAME|all")]
    pub adapter: Option<String>,
    /// N random and simulated stacks (with INPUT too: both).
    #[arg(long, value_name = "N")]
    pub random: Option<usize>,
    /// The seed of `--random`.
    #[arg(long, value_name = "S", default_value_t = 1)]
    pub seed: u64,
    /// Frame sides the random cases draw from (large ones less often).
    #[arg(long, value_delimiter = ',', default_value = "64,200,517,1024")]
    pub sizes: Vec<u32>,
    /// Pixel formats the random cases draw from.
    #[arg(
        long,
        value_delimiter = ',',
        value_enum,
        default_value = "gray8,gray16,rgb8"
    )]
    pub formats: Vec<FormatArg>,
    /// Write a JUnit XML report (one test case per case) to FILE.
    #[arg(long, value_name = "FILE")]
    pub junit: Option<PathBuf>,
    /// Print the summary as one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
    /// Without a GPU adapter, report a skip and exit 0 rather than fail.
    #[arg(long)]
    pub allow_no_gpu: bool,
    /// Folder for the images of a mismatch (created if missing).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// TEST ONLY: perturbs one pixel of every GPU result after readback,
    /// so that every case must fail (tests/verify.rs).
    #[arg(long, hide = true)]
    pub test_only_perturb_gpu_readback: bool,
}

pub fn run(args: VerifyArgs) -> Result<()> {
    if args.inputs.is_empty() && args.random.is_none() {
        bail!("verify needs frames (INPUT...) or --random N");
    }
    let spec = RandomSpec {
        count: args.random.unwrap_or(0),
        seed: args.seed,
        sizes: args.sizes.clone(),
        formats: args.formats.iter().map(|&f| f.into()).collect(),
    };
    spec.validate()?;
    let user_cases = if args.inputs.is_empty() {
        Vec::new()
    } else {
        let frames = allfocus::io::load_frames(&args.inputs)?;
        frame_cases(frames)?
    };
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let contexts = match contexts(args.adapter.as_deref()) {
        Ok(c) => c,
        // Only a machine without any adapter skips; a name that matches none is an error.
        Err(e) if args.allow_no_gpu && list_adapters().is_empty() => {
            let reason = super::one_line(&e.to_string());
            eprintln!("skip: {reason}; nothing was verified (--allow-no-gpu)");
            return finish(&args, Report::skipped(&reason));
        }
        Err(e) => {
            return Err(anyhow::Error::new(e).context(
                "verify needs a GPU adapter to compare with the CPU (--allow-no-gpu skips)",
            ))
        }
    };
    let options = Options {
        perturb_gpu: args.test_only_perturb_gpu_readback,
    };
    let mut verifiers: Vec<Verifier> = contexts
        .into_iter()
        .map(|c| Verifier::new(c, options))
        .collect();
    let mut reports: Vec<AdapterReport> = verifiers.iter().map(|v| v.adapter_report()).collect();
    let single = reports.len() == 1;
    let dirs: Vec<PathBuf> = reports
        .iter()
        .enumerate()
        .map(|(i, r)| match single {
            true => args.out.clone(),
            false => args.out.join(format!("{i}-{}", slug(&r.adapter))),
        })
        .collect();
    let total = (user_cases.len() + spec.count) * verifiers.len();
    let mut progress = super::Progress::new(total, "verify");
    let mut run_case = |case: &Case| {
        for (i, v) in verifiers.iter_mut().enumerate() {
            let r = v.run(case, &dirs[i]);
            if r.status != Status::Pass {
                for line in r.problems() {
                    eprintln!("FAIL {} [{}]: {line}", r.name, reports[i].adapter);
                }
                if !r.images.is_empty() {
                    eprintln!("     images in {}", dirs[i].join(&r.name).display());
                }
            }
            reports[i].cases.push(r);
            progress.inc();
        }
    };
    for case in &user_cases {
        run_case(case);
    }
    for i in 0..spec.count {
        run_case(&random_case(&spec, i)?);
    }
    drop(progress);
    let seed = args.random.map(|_| args.seed);
    finish(&args, Report::new(reports, seed, options.perturb_gpu))
}

/// Writes `--junit`, prints the summary; an error when a case failed.
fn finish(args: &VerifyArgs, report: Report) -> Result<()> {
    if let Some(path) = &args.junit {
        std::fs::write(path, report.junit())
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    if args.json {
        say!("{}", serde_json::to_string(&report)?);
    } else {
        print_summary(&report);
    }
    if report.status == Status::Fail {
        bail!(
            "verify: {} of {} cases differ between the CPU and the GPU or failed (see above, images in {})",
            report.failed,
            report.failed + report.passed,
            args.out.display()
        );
    }
    Ok(())
}

fn print_summary(r: &Report) {
    if let Some(reason) = &r.skip_reason {
        say!("verify: skipped, nothing compared ({reason})");
        return;
    }
    for a in &r.adapters {
        let count = |s: Status| a.cases.iter().filter(|c| c.status == s).count();
        let passed = count(Status::Pass);
        let time: f64 = a.cases.iter().map(|c| c.time_s).sum();
        say!(
            "verify on {} ({}, {}): {} cases, {passed} passed, {} failed, {time:.1} s",
            a.adapter,
            a.backend,
            a.device_type,
            a.cases.len(),
            a.cases.len() - passed
        );
    }
    let stages: Vec<&str> = r.not_covered.iter().map(|n| n.stage.as_str()).collect();
    say!(
        "compared: {}; not covered (no GPU twin yet): {}",
        r.stages.join(", "),
        stages.join(", ")
    );
}

/// The contexts `--adapter` names: the selected or best adapter, or with
/// `all` every adapter `allfocus info` lists (one cached context each).
fn contexts(adapter: Option<&str>) -> allfocus::Result<Vec<Arc<GpuContext>>> {
    let names: Vec<String> = match adapter {
        Some("all") => {
            let mut names: Vec<String> = list_adapters().into_iter().map(|a| a.name).collect();
            names.dedup();
            if names.is_empty() {
                return Err(allfocus::Error::NoAdapter(
                    " (Vulkan, Metal or DX12)".into(),
                ));
            }
            names
        }
        Some(name) => vec![name.to_string()],
        None => return Ok(vec![shared_context()?]),
    };
    names
        .iter()
        .map(|name| {
            select_adapter(name)?;
            shared_context()
        })
        .collect()
}

/// An adapter name as a folder name.
fn slug(name: &str) -> String {
    let s: String = name
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() {
                c.to_ascii_lowercase()
            } else {
                '-'
            }
        })
        .collect();
    s.split('-')
        .filter(|p| !p.is_empty())
        .collect::<Vec<_>>()
        .join("-")
}
