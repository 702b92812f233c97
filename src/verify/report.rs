//! What `verify` reports: per adapter and case, pass or the mismatches;
//! the JSON summary (serde), the JUnit XML CI systems show, and the images
//! of a mismatch.

use std::path::{Path, PathBuf};

use crate::error::Result;
use crate::frame::Frame;
use crate::io::{write_png, write_tiff_f32};

use super::compare::{Data, Difference, Mismatch, Output};
use super::tolerance::{Tolerances, TOLERANCES};

/// A case's outcome.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Status {
    Pass,
    /// An output differs beyond its tolerance.
    Fail,
    /// A backend failed (a GPU error, a device limit).
    Error,
    /// Not run: no GPU adapter (`--allow-no-gpu`).
    Skipped,
}

/// One case on one adapter.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CaseReport {
    pub name: String,
    pub stage: String,
    pub status: Status,
    pub time_s: f64,
    /// Bands of rows the GPU cut the frame into (stack stages).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bands: Option<usize>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub mismatches: Vec<Mismatch>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    /// The CPU, GPU and difference images of each mismatch.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub images: Vec<PathBuf>,
}

impl CaseReport {
    /// One line per problem (empty for a pass).
    pub fn problems(&self) -> Vec<String> {
        let mut out: Vec<String> = self.mismatches.iter().map(|m| m.to_string()).collect();
        out.extend(self.error.clone());
        out
    }
}

/// Every case on one adapter.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AdapterReport {
    pub adapter: String,
    pub backend: String,
    pub device_type: String,
    pub driver: String,
    pub cases: Vec<CaseReport>,
}

/// A stage the GPU does not run yet, so `verify` cannot compare it.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct NotCovered {
    pub stage: String,
    pub reason: String,
}

/// The stages without a GPU twin (docs/design.md, "Where new code goes").
pub fn not_covered() -> Vec<NotCovered> {
    let cpu_only = |stage: &str| NotCovered {
        stage: stage.into(),
        reason: "CPU only: no GPU twin yet".into(),
    };
    vec![cpu_only("depth-filter"), cpu_only("depth-fusion")]
}

/// `verify`'s summary (`--json`).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Report {
    /// `pass`, `fail` (an output differs or a backend failed) or `skipped`
    /// (no adapter, `--allow-no-gpu`).
    pub status: Status,
    pub passed: usize,
    pub failed: usize,
    pub skipped: usize,
    /// The seed of `--random`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    /// Why nothing ran (`skipped`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub skip_reason: Option<String>,
    /// Set when the GPU results were perturbed on purpose (test-only).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub perturbed: bool,
    pub tolerances: Tolerances,
    /// The stages compared, and those not covered.
    pub stages: Vec<String>,
    pub not_covered: Vec<NotCovered>,
    pub adapters: Vec<AdapterReport>,
}

impl Report {
    /// A report of `adapters`' cases, the totals counted.
    pub fn new(adapters: Vec<AdapterReport>, seed: Option<u64>, perturbed: bool) -> Report {
        let all = || adapters.iter().flat_map(|a| a.cases.iter());
        let passed = all().filter(|c| c.status == Status::Pass).count();
        let skipped = all().filter(|c| c.status == Status::Skipped).count();
        let failed = all().count() - passed - skipped;
        let status = if failed > 0 {
            Status::Fail
        } else if passed == 0 {
            Status::Skipped
        } else {
            Status::Pass
        };
        Report {
            status,
            passed,
            failed,
            skipped,
            seed,
            skip_reason: None,
            perturbed,
            tolerances: TOLERANCES,
            stages: super::Stage::ALL
                .iter()
                .map(|s| s.name().to_string())
                .collect(),
            not_covered: not_covered(),
            adapters,
        }
    }

    /// Nothing ran, for `reason` (no adapter): one skipped case, so that CI
    /// shows a skip, never a pass.
    pub fn skipped(reason: &str) -> Report {
        let case = CaseReport {
            name: "gpu-equals-cpu".into(),
            stage: "all".into(),
            status: Status::Skipped,
            time_s: 0.0,
            bands: None,
            mismatches: Vec::new(),
            error: None,
            images: Vec::new(),
        };
        let none = AdapterReport {
            adapter: "none".into(),
            backend: String::new(),
            device_type: String::new(),
            driver: String::new(),
            cases: vec![case],
        };
        let mut r = Report::new(vec![none], None, false);
        r.skip_reason = Some(reason.to_string());
        r
    }

    /// The JUnit XML of the report: one test suite per adapter, one test
    /// case per case (`failure` for a mismatch, `error` for a failed
    /// backend, `skipped`).
    pub fn junit(&self) -> String {
        let mut x = String::from("<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n");
        let total: f64 = self
            .adapters
            .iter()
            .flat_map(|a| &a.cases)
            .map(|c| c.time_s)
            .sum();
        let count = |a: &AdapterReport, s: Status| a.cases.iter().filter(|c| c.status == s).count();
        x += &format!(
            "<testsuites name=\"allfocus verify\" tests=\"{}\" failures=\"{}\" skipped=\"{}\" time=\"{total:.3}\">\n",
            self.passed + self.failed + self.skipped,
            self.failed,
            self.skipped
        );
        for a in &self.adapters {
            let time: f64 = a.cases.iter().map(|c| c.time_s).sum();
            x += &format!(
                "  <testsuite name=\"{}\" tests=\"{}\" failures=\"{}\" errors=\"{}\" skipped=\"{}\" time=\"{time:.3}\">\n",
                esc(&format!("allfocus verify: {}", a.adapter)),
                a.cases.len(),
                count(a, Status::Fail),
                count(a, Status::Error),
                count(a, Status::Skipped),
            );
            for c in &a.cases {
                x += &format!(
                    "    <testcase classname=\"{}\" name=\"{}\" time=\"{:.3}\"",
                    esc(&format!("allfocus.verify.{}", c.stage)),
                    esc(&c.name),
                    c.time_s
                );
                let body = c.problems().join("\n");
                let first = body.lines().next().unwrap_or_default();
                match c.status {
                    Status::Pass => x += "/>\n",
                    Status::Skipped => {
                        let why = self.skip_reason.as_deref().unwrap_or("not run");
                        x += &format!(
                            ">\n      <skipped message=\"{}\"/>\n    </testcase>\n",
                            esc(why)
                        );
                    }
                    Status::Fail | Status::Error => {
                        let tag = if c.status == Status::Fail {
                            "failure"
                        } else {
                            "error"
                        };
                        let mut text = body.clone();
                        for p in &c.images {
                            text += &format!("\n{}", p.display());
                        }
                        x += &format!(
                            ">\n      <{tag} message=\"{}\">{}</{tag}>\n    </testcase>\n",
                            esc(first),
                            esc(&text)
                        );
                    }
                }
            }
            x += "  </testsuite>\n";
        }
        x += "</testsuites>\n";
        x
    }
}

/// XML-escaped text (attributes and content), control characters dropped.
fn esc(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for ch in s.chars() {
        match ch {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&apos;"),
            '\n' | '\t' => out.push(ch),
            c if c.is_control() => {}
            c => out.push(c),
        }
    }
    out
}

/// Writes `<output>_cpu`, `<output>_gpu` (PNG for integer images and maps,
/// 32-bit float TIFF for peak and float outputs) and `<output>_diff.png`
/// (255 where the pixel differs beyond tolerance) into `dir`.
pub fn write_images(
    dir: &Path,
    cpu: &Output<'_>,
    gpu: &Output<'_>,
    diff: &Difference,
) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir).map_err(|e| crate::Error::io(dir, e))?;
    let mut paths = Vec::new();
    for (side, o) in [("cpu", cpu), ("gpu", gpu)] {
        let ext = match o.data {
            Data::U32(_) | Data::F32(_) => "tif",
            _ => "png",
        };
        let path = dir.join(format!("{}_{side}.{ext}", o.name));
        write_output(&path, o)?;
        paths.push(path);
    }
    let mask = diff.mask.iter().map(|&d| if d { 255 } else { 0 }).collect();
    let path = dir.join(format!("{}_diff.png", cpu.name));
    write_png(&path, &Frame::gray8(cpu.width, cpu.height, mask)?)?;
    paths.push(path);
    Ok(paths)
}

fn write_output(path: &Path, o: &Output<'_>) -> Result<()> {
    let (w, h) = (o.width, o.height);
    match o.data {
        Data::Image(f) => write_png(path, f),
        Data::U8(s) => write_png(path, &Frame::gray8(w, h, s.to_vec())?),
        Data::U16(s) => write_png(path, &Frame::gray16(w, h, s.to_vec())?),
        Data::U32(s) => {
            let v: Vec<f32> = s.iter().map(|&v| v as f32).collect();
            write_tiff_f32(path, w, h, &v)
        }
        Data::F32(s) => write_tiff_f32(path, w, h, s),
    }
}
