//! `batch.json` and `batch.csv`: one row per stack, written atomically; and
//! `--merge`, which joins the per-shard reports into one.

use std::collections::BTreeMap;
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use allfocus::focus::FocusMeasure;
use allfocus::io::{natural_cmp, write_atomic};
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

/// What became of a stack.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Status {
    /// Stacked and written.
    Ok,
    /// Stacking or writing failed; `error` says why.
    Failed,
    /// `--resume`: its outputs were complete and up to date.
    Skipped,
    /// Never started: the batch was interrupted first.
    NotRun,
}

impl Status {
    pub fn as_str(self) -> &'static str {
        match self {
            Status::Ok => "ok",
            Status::Failed => "failed",
            Status::Skipped => "skipped",
            Status::NotRun => "not_run",
        }
    }
}

/// One stack's row of `batch.json` / `batch.csv`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Row {
    pub name: String,
    pub input: String,
    pub output: String,
    pub status: Status,
    pub planes: Option<usize>,
    pub width: Option<u32>,
    pub height: Option<u32>,
    pub decode_s: Option<f64>,
    pub compute_s: Option<f64>,
    pub encode_s: Option<f64>,
    /// The stack's whole time in this run, setup and listing included.
    pub total_s: Option<f64>,
    pub error: Option<String>,
    /// Images of the stack's folder left out: not in its numbered series.
    #[serde(default)]
    pub skipped: Vec<String>,
}

impl Row {
    /// The file names (without folders) of the stack's skipped images.
    pub fn skipped_names(&self) -> Vec<String> {
        self.skipped
            .iter()
            .map(|p| {
                Path::new(p)
                    .file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_default()
            })
            .collect()
    }

    /// A row with only the names and a status.
    pub fn new(name: &str, input: &Path, output: &Path, status: Status) -> Row {
        Row {
            name: name.to_string(),
            input: input.display().to_string(),
            output: output.display().to_string(),
            status,
            planes: None,
            width: None,
            height: None,
            decode_s: None,
            compute_s: None,
            encode_s: None,
            total_s: None,
            error: None,
            skipped: Vec::new(),
        }
    }
}

/// The batch's shard, `--shard INDEX/COUNT`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ShardInfo {
    pub index: usize,
    pub count: usize,
}

/// The stacking parameters, as given (`swing_um` null = 1 µm per plane).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BatchParameters {
    pub measure: FocusMeasure,
    pub dispersion_radius: u32,
    pub area_radius: u32,
    pub swing_um: Option<f32>,
    pub descending: bool,
}

/// Rows per status.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Counts {
    pub total: usize,
    pub ok: usize,
    pub failed: usize,
    pub skipped: usize,
    pub not_run: usize,
}

impl Counts {
    pub fn of(rows: &[Row]) -> Counts {
        let mut c = Counts {
            total: rows.len(),
            ..Counts::default()
        };
        for r in rows {
            match r.status {
                Status::Ok => c.ok += 1,
                Status::Failed => c.failed += 1,
                Status::Skipped => c.skipped += 1,
                Status::NotRun => c.not_run += 1,
            }
        }
        c
    }
}

/// The content of `batch.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct BatchReport {
    /// Format version of this file.
    pub version: u32,
    /// The ROOT folder or manifest (the first shard's, when merged).
    pub input: String,
    pub out: String,
    /// This run's shard; null for a whole batch or a merge.
    pub shard: Option<ShardInfo>,
    /// The number of stacks of the whole batch, before sharding.
    pub batch_stacks: usize,
    pub jobs: usize,
    /// `cpu` or `gpu`, chosen once for the batch.
    pub backend: String,
    pub adapter: Option<String>,
    pub backend_reason: String,
    pub parameters: BatchParameters,
    pub resume: bool,
    /// Stopped by Ctrl-C / SIGTERM before every stack ran.
    pub interrupted: bool,
    /// Wall time of the run (of the slowest shard, when merged).
    pub wall_s: f64,
    pub counts: Counts,
    /// The reports merged into this one (`--merge`); empty otherwise.
    pub merged_from: Vec<String>,
    pub stacks: Vec<Row>,
}

/// `batch`, or `batch.shard-I-of-N` for a shard.
pub fn report_stem(shard: Option<ShardInfo>) -> String {
    match shard {
        Some(s) => format!("batch.shard-{}-of-{}", s.index, s.count),
        None => "batch".to_string(),
    }
}

/// Writes `DIR/STEM.json` and `DIR/STEM.csv` atomically; returns both paths.
pub fn write_report(dir: &Path, stem: &str, report: &BatchReport) -> Result<[PathBuf; 2]> {
    let json = dir.join(format!("{stem}.json"));
    let csv = dir.join(format!("{stem}.csv"));
    let mut bytes = serde_json::to_vec_pretty(report)?;
    bytes.push(b'\n');
    write_atomic(&json, |w| {
        w.write_all(&bytes).map_err(|source| allfocus::Error::Io {
            path: json.clone(),
            source,
        })
    })?;
    let text = to_csv(&report.stacks);
    write_atomic(&csv, |w| {
        w.write_all(text.as_bytes())
            .map_err(|source| allfocus::Error::Io {
                path: csv.clone(),
                source,
            })
    })?;
    Ok([json, csv])
}

/// The CSV columns, in order.
pub const CSV_HEADER: &str =
    "name,input,output,status,planes,width,height,decode_s,compute_s,encode_s,total_s,error,skipped";

/// RFC 4180 CSV: a header, then one line per row; fields holding a comma,
/// quote or line break are quoted, quotes doubled; nulls are empty.
pub fn to_csv(rows: &[Row]) -> String {
    fn field(s: &str) -> String {
        if s.contains([',', '"', '\n', '\r']) {
            format!("\"{}\"", s.replace('"', "\"\""))
        } else {
            s.to_string()
        }
    }
    fn num<T: ToString>(v: Option<T>) -> String {
        v.map(|v| v.to_string()).unwrap_or_default()
    }
    fn secs(v: Option<f64>) -> String {
        v.map(|v| format!("{v:.6}")).unwrap_or_default()
    }
    let mut out = String::from(CSV_HEADER);
    out.push_str("\r\n");
    for r in rows {
        let cells = [
            field(&r.name),
            field(&r.input),
            field(&r.output),
            r.status.as_str().to_string(),
            num(r.planes),
            num(r.width),
            num(r.height),
            secs(r.decode_s),
            secs(r.compute_s),
            secs(r.encode_s),
            secs(r.total_s),
            field(r.error.as_deref().unwrap_or("")),
            // The skipped files' names, `;`-separated.
            field(&r.skipped_names().join(";")),
        ];
        out.push_str(&cells.join(","));
        out.push_str("\r\n");
    }
    out
}

/// The report files to merge: the files given, and every
/// `batch.shard-*-of-*.json` of the folders given.
fn merge_inputs(paths: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let mut files = Vec::new();
    for p in paths {
        if p.is_dir() {
            let mut found: Vec<PathBuf> = fs::read_dir(p)
                .with_context(|| format!("cannot read {}", p.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|f| {
                    let name = f.file_name().unwrap_or_default().to_string_lossy();
                    name.starts_with("batch.shard-") && name.ends_with(".json")
                })
                .collect();
            if found.is_empty() {
                bail!("{}: no batch.shard-*-of-*.json files", p.display());
            }
            found.sort_by(|a, b| natural_cmp(&a.to_string_lossy(), &b.to_string_lossy()));
            files.extend(found);
        } else {
            files.push(p.clone());
        }
    }
    Ok(files)
}

/// Merges shard reports into one: the same parameters and shard count in
/// all, every shard present once, no stack twice. Rows sorted by name.
pub fn merge(paths: &[PathBuf], out: &Path) -> Result<BatchReport> {
    let files = merge_inputs(paths)?;
    let mut reports = Vec::with_capacity(files.len());
    for f in &files {
        let text = fs::read_to_string(f).with_context(|| format!("cannot read {}", f.display()))?;
        let r: BatchReport = serde_json::from_str(&text)
            .with_context(|| format!("{} is not an allfocus batch report", f.display()))?;
        reports.push(r);
    }
    let first = &reports[0];
    let mut shards: BTreeMap<usize, &Path> = BTreeMap::new();
    for (r, f) in reports.iter().zip(&files) {
        if r.parameters != first.parameters {
            bail!(
                "{} and {} were made with different parameters",
                files[0].display(),
                f.display()
            );
        }
        match (r.shard, first.shard) {
            (Some(s), Some(s0)) if s.count == s0.count => {
                if let Some(other) = shards.insert(s.index % s.count, f) {
                    bail!(
                        "{} and {} are the same shard ({}/{})",
                        other.display(),
                        f.display(),
                        s.index,
                        s.count
                    );
                }
            }
            (None, None) => {}
            _ => bail!(
                "{} and {} come from different shardings",
                files[0].display(),
                f.display()
            ),
        }
    }
    if let Some(s0) = first.shard {
        let missing: Vec<String> = (0..s0.count)
            .filter(|i| !shards.contains_key(i))
            .map(|i| format!("{i}/{}", s0.count))
            .collect();
        if !missing.is_empty() {
            bail!("shard(s) {} missing from the merge", missing.join(", "));
        }
    }
    let mut seen: BTreeMap<&str, &Path> = BTreeMap::new();
    for (r, f) in reports.iter().zip(&files) {
        for row in &r.stacks {
            if let Some(other) = seen.insert(&row.name, f) {
                bail!(
                    "stack {} appears twice: in {} and in {}",
                    row.name,
                    other.display(),
                    f.display()
                );
            }
        }
    }
    if first.shard.is_some() && seen.len() != first.batch_stacks {
        bail!(
            "the shards hold {} stacks, but the batch has {}",
            seen.len(),
            first.batch_stacks
        );
    }
    let mut rows: Vec<Row> = reports.iter().flat_map(|r| r.stacks.clone()).collect();
    rows.sort_by(|a, b| natural_cmp(&a.name, &b.name));
    Ok(BatchReport {
        version: first.version,
        input: first.input.clone(),
        out: out.display().to_string(),
        shard: None,
        batch_stacks: rows.len(),
        jobs: first.jobs,
        backend: first.backend.clone(),
        adapter: first.adapter.clone(),
        backend_reason: first.backend_reason.clone(),
        parameters: first.parameters,
        resume: reports.iter().any(|r| r.resume),
        interrupted: reports.iter().any(|r| r.interrupted),
        wall_s: reports.iter().map(|r| r.wall_s).fold(0.0, f64::max),
        counts: Counts::of(&rows),
        merged_from: files.iter().map(|f| f.display().to_string()).collect(),
        stacks: rows,
    })
}
