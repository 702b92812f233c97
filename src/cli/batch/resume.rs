//! `--resume`: whether a stack's outputs are complete and up to date.

use std::fs;
use std::path::Path;

use allfocus::io::{tmp_path, FrameSource};
use serde_json::Value;

use super::discover::StackSpec;
use crate::cli::stack::StackOptions;
use allfocus::output::{
    AIF_PNG, AIF_TIF, ALIGN_JSON, CONFIDENCE_TIF, DEPTH_COLOR_PNG, DEPTH_RAW_TIF, DEPTH_TIF,
    HEIGHT_PNG, INDEX_PNG, MASK_PNG, SUMMARY_JSON,
};

/// What an earlier run recorded of a stack that is up to date.
pub struct Prior {
    pub planes: usize,
    pub width: u32,
    pub height: u32,
}

/// `Some` when `out/summary.json` exists and (1) its parameters equal
/// `opts` (measure, radii, direction, and the SWING after its default of
/// 1 µm per plane), (2) it lists the
/// same input file names in the same order as the stack has now, each last
/// modified before `summary.json` was written, and (3) every output it lists
/// exists. The backend is not compared: both give the same results.
pub fn up_to_date(spec: &StackSpec, out: &Path, opts: &StackOptions) -> Option<Prior> {
    let path = out.join(SUMMARY_JSON);
    let written = fs::metadata(&path).ok()?.modified().ok()?;
    let v: Value = serde_json::from_slice(&fs::read(&path).ok()?).ok()?;
    let planes = v["planes"].as_u64()? as usize;
    let p = &v["parameters"];
    let swing = opts.swing_um.unwrap_or(planes as f32);
    let same = p["measure"] == serde_json::to_value(opts.measure).ok()?
        && p["dispersion_radius"].as_u64()? == u64::from(opts.focus.dispersion_radius)
        && p["area_radius"].as_u64()? == u64::from(opts.focus.area_radius)
        && p["descending"].as_bool()? == opts.descending
        && p["swing_um"].as_f64()? as f32 == swing
        && same_alignment(&v["alignment"], opts)
        && same_depth_and_fusion(p, opts);
    if !same {
        return None;
    }
    let source = FrameSource::open_with(&spec.inputs, &opts.discovery).ok()?;
    let recorded = v["inputs"].as_array()?;
    if source.len() != planes || recorded.len() != source.inputs().len() {
        return None;
    }
    for (old, now) in recorded.iter().zip(source.inputs()) {
        if Path::new(old.as_str()?).file_name() != now.file_name() {
            return None;
        }
        if fs::metadata(now).ok()?.modified().ok()? >= written {
            return None;
        }
    }
    for name in v["outputs"].as_array()? {
        if !out.join(name.as_str()?).is_file() {
            return None;
        }
    }
    Some(Prior {
        planes,
        width: v["width"].as_u64()? as u32,
        height: v["height"].as_u64()? as u32,
    })
}

/// Whether a result's `alignment` (summary.json) was made with the
/// alignment settings of `opts`; results from before alignment existed were
/// not aligned, which `--align none` alone reproduces.
fn same_alignment(a: &Value, opts: &StackOptions) -> bool {
    if a.is_null() {
        return opts.align.mode == allfocus::align::AlignMode::None && !opts.crop;
    }
    serde_json::to_value(opts.align.mode).ok().as_ref() == Some(&a["mode"])
        && serde_json::to_value(opts.align.model).ok().as_ref() == Some(&a["model"])
        && a["reference_requested"].as_u64() == opts.align.reference.map(|r| r as u64)
        && a["crop_requested"].as_bool() == Some(opts.crop)
        && a["exposure"].as_bool().unwrap_or(false) == opts.align.exposure
}

/// Whether the result was made with `opts`' depth filter (and its
/// parameters) and fusion; results from before they existed were made with
/// none and select.
fn same_depth_and_fusion(p: &Value, opts: &StackOptions) -> bool {
    let or = |key: &str, old: &str| p.get(key).cloned().unwrap_or_else(|| Value::from(old));
    let params =
        (opts.depth_filter != allfocus::depth::DepthFilter::None).then_some(opts.depth_params);
    // Parsed, not compared as JSON: an f32 written and read back as f64
    // is the same value only once parsed into f32 again.
    let recorded: Option<Option<allfocus::depth::DepthFilterParams>> =
        serde_json::from_value(p.get("depth_filter_params").cloned().unwrap_or(Value::Null)).ok();
    serde_json::to_value(opts.depth_filter).ok() == Some(or("depth_filter", "none"))
        && serde_json::to_value(opts.fusion).ok() == Some(or("fusion", "select"))
        && recorded == Some(params)
}

/// Removes the `NAME.tmp` files a killed run may have left in `out`.
pub fn remove_stale_temps(out: &Path) {
    for name in [
        AIF_PNG,
        AIF_TIF,
        HEIGHT_PNG,
        INDEX_PNG,
        DEPTH_TIF,
        CONFIDENCE_TIF,
        DEPTH_RAW_TIF,
        MASK_PNG,
        DEPTH_COLOR_PNG,
        ALIGN_JSON,
        SUMMARY_JSON,
    ] {
        let tmp = tmp_path(&out.join(name));
        if tmp.is_file() {
            let _ = fs::remove_file(tmp);
        }
    }
}
