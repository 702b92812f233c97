//! `locate`: finger tips, a pipette and spheres in 3-D, as `allfocus locate`
//! finds them (src/cli/locate.rs), returned as locate.json's text.

use std::path::PathBuf;
use std::time::Instant;

use allfocus::frame::{Frame, Pixels};
use allfocus::locate::report::{self, LocateReport};
use allfocus::locate::{Geometry, Layout, Method};
use allfocus::{Backend, Error, FocusParams, StackConfig, StackResult, Stacker};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::{compute, parse_enum, simulated_stack, PyStackResult};

struct Opts {
    fingers: bool,
    pipette: bool,
    spheres: bool,
    method: Option<Method>,
    swing_um: Option<f64>,
    um_per_px: Option<f64>,
    layout: Option<Layout>,
    descending: bool,
    out: Option<PathBuf>,
}

fn opts(d: &Bound<'_, PyDict>) -> PyResult<Opts> {
    let get = |k: &str| d.get_item(k).ok().flatten().filter(|v| !v.is_none());
    let flag = |k: &str| -> PyResult<bool> {
        get(k)
            .map(|v| v.extract())
            .transpose()
            .map(|v| v.unwrap_or(false))
    };
    let positive = |k: &str| -> PyResult<Option<f64>> {
        let v: Option<f64> = get(k).map(|v| v.extract()).transpose()?;
        if let Some(p) = v {
            if !(p.is_finite() && p > 0.0) {
                return Err(pyo3::exceptions::PyValueError::new_err(format!(
                    "{k} {p} must be a positive number"
                )));
            }
        }
        Ok(v)
    };
    Ok(Opts {
        fingers: flag("fingers")?,
        pipette: flag("pipette")?,
        spheres: flag("spheres")?,
        method: get("method")
            .map(|v| parse_enum::<Method>("method", &v.extract::<String>()?))
            .transpose()?,
        swing_um: positive("swing_um")?,
        um_per_px: positive("um_per_px")?,
        layout: get("layout")
            .map(|v| parse_enum::<Layout>("layout", &v.extract::<String>()?))
            .transpose()?,
        descending: flag("descending")?,
        out: get("out").map(|v| v.extract()).transpose()?,
    })
}

struct Sweep {
    /// A `stack --crop` result's rectangle of the reference frame.
    crop: Option<[u32; 4]>,
    result: StackResult,
    frames: Option<Vec<Frame>>,
    geom: Geometry,
    scene: Option<allfocus::sim::Scene>,
    stack_ms: f64,
}

/// A stack result as `allfocus locate` reads a result folder: the AIF,
/// HEIGHT and the paper's per-pixel depth.
fn from_result(
    r: &StackResult,
    planes: usize,
    o: &Opts,
    um_per_px: Option<f64>,
    crop: Option<[u32; 4]>,
) -> Sweep {
    let n = r.depth_um.len();
    let swing = o.swing_um.unwrap_or(r.swing_um as f64);
    Sweep {
        crop,
        result: StackResult {
            width: r.width,
            height: r.height,
            planes: planes as u32,
            swing_um: swing as f32,
            planes_pushed: planes as u32,
            aif: r.aif.clone(),
            index: vec![0; n],
            height_map: r.height_map.clone(),
            peak: vec![0; n],
            depth_um: r.depth_um.clone(),
            confidence: vec![0.0; n],
            depth_regularized_um: Vec::new(),
            trusted: Vec::new(),
        },
        frames: None,
        geom: Geometry {
            um_per_px: o.um_per_px.or(um_per_px).unwrap_or(1.0),
            swing_um: swing,
            planes,
        },
        scene: None,
        stack_ms: 0.0,
    }
}

/// Frames of one sweep, stacked as `allfocus locate` stacks them.
fn from_frames(inputs: &[PathBuf], o: &Opts) -> allfocus::Result<Sweep> {
    let (inputs, truth) = match simulated_stack(inputs)? {
        Some((frames, truth)) => (frames, Some(truth)),
        None => (inputs.to_vec(), None),
    };
    let mut frames = allfocus::io::load_frames(&inputs)?;
    let descending = o.descending
        ^ truth
            .as_ref()
            .is_some_and(|t| t.direction == allfocus::sim::Direction::Down);
    if descending {
        frames.reverse();
    }
    let n = frames.len();
    let swing = o
        .swing_um
        .or(truth.as_ref().map(|t| t.swing_um))
        .unwrap_or(n as f64);
    let um_per_px = o
        .um_per_px
        .or(truth.as_ref().map(|t| t.um_per_px))
        .unwrap_or(1.0);
    let first = frames.first().ok_or(Error::EmptyStack)?;
    let cfg = StackConfig::new(first.width(), first.height(), first.format(), n)
        .with_swing(swing as f32)
        .with_focus(FocusParams::default());
    let start = Instant::now();
    let mut stacker = Stacker::new(cfg, Backend::Cpu)?;
    for (k, f) in frames.iter().enumerate() {
        stacker.push(f, k)?;
    }
    let result = stacker.finish()?;
    Ok(Sweep {
        crop: None,
        result,
        frames: Some(frames),
        geom: Geometry {
            um_per_px,
            swing_um: swing,
            planes: n,
        },
        scene: truth.map(|t| t.scene),
        stack_ms: start.elapsed().as_secs_f64() * 1e3,
    })
}

/// `allfocus locate`'s analysis of a sweep: locate.json's text.
fn run(sweep: Sweep, o: &Opts) -> allfocus::Result<String> {
    let (method, layout) = report::choose(
        o.method,
        o.layout,
        sweep.scene == Some(allfocus::sim::Scene::Needles),
    );
    let (mut report, overlay) = LocateReport::search(
        method,
        layout,
        &sweep.result,
        sweep.frames.as_deref(),
        &sweep.geom,
        report::Wanted {
            fingers: o.fingers,
            pipette: o.pipette,
            spheres: o.spheres,
        },
        sweep.stack_ms,
    )?;
    // The overlay shows the result's pixels; the report the reference's.
    if let Some(rect) = sweep.crop {
        report.uncrop(rect);
    }
    if let Some(out) = &o.out {
        report.write(out, &overlay)?;
    }
    let json = report.to_json_pretty()?;
    Ok(String::from_utf8_lossy(&json).into_owned())
}

/// Locates in a StackResult (as `allfocus locate` in its saved folder).
#[pyfunction]
pub fn locate_result(
    py: Python<'_>,
    result: &PyStackResult,
    opts: &Bound<'_, PyDict>,
) -> PyResult<String> {
    let o = self::opts(opts)?;
    let (r, planes, um_per_px, crop) = result.with(|s| {
        (
            s.result.clone(),
            s.summary.planes,
            s.metadata.um_per_px,
            s.summary.alignment.crop,
        )
    });
    compute(py, move || {
        run(from_result(&r, planes, &o, um_per_px, crop), &o)
    })
}

/// Locates in a result folder or in the frames of one sweep.
#[pyfunction]
pub fn locate_paths(
    py: Python<'_>,
    paths: Vec<PathBuf>,
    opts: &Bound<'_, PyDict>,
) -> PyResult<String> {
    let o = self::opts(opts)?;
    compute(py, move || {
        let sweep = match paths.as_slice() {
            [dir]
                if dir.is_dir()
                    && dir.join(allfocus::output::SUMMARY_JSON).is_file()
                    && dir.join(allfocus::output::HEIGHT_PNG).is_file() =>
            {
                result_folder(dir, &o)?
            }
            _ => from_frames(&paths, &o)?,
        };
        run(sweep, &o)
    })
}

fn result_folder(dir: &std::path::Path, o: &Opts) -> allfocus::Result<Sweep> {
    use allfocus::output::{AIF_PNG, AIF_TIF, DEPTH_RAW_TIF, DEPTH_TIF, HEIGHT_PNG, SUMMARY_JSON};
    let path = dir.join(SUMMARY_JSON);
    let bad = |why: &str| Error::Decode {
        path: path.clone(),
        message: why.to_string(),
    };
    let text = std::fs::read(&path).map_err(|e| Error::Io {
        path: path.clone(),
        source: e,
    })?;
    let summary: serde_json::Value =
        serde_json::from_slice(&text).map_err(|_| bad("not valid JSON"))?;
    let planes = summary["planes"]
        .as_u64()
        .ok_or_else(|| bad("no `planes`"))? as usize;
    let swing = o
        .swing_um
        .or_else(|| summary["parameters"]["swing_um"].as_f64())
        .ok_or_else(|| bad("no SWING: pass swing_um"))?;
    let um_per_px = summary["parameters"]["um_per_px"].as_f64();
    let aif_path = [AIF_PNG, AIF_TIF]
        .iter()
        .map(|n| dir.join(n))
        .find(|p| p.is_file())
        .ok_or_else(|| bad("the result folder has no aif.png or aif.tif"))?;
    let aif = allfocus::io::read_image(&aif_path)?;
    let Pixels::Gray8(height_map) = allfocus::io::read_image(dir.join(HEIGHT_PNG))?.into_pixels()
    else {
        return Err(bad("height.png is not an 8-bit grey image"));
    };
    let depth_file = [DEPTH_RAW_TIF, DEPTH_TIF]
        .iter()
        .map(|n| dir.join(n))
        .find(|p| p.is_file())
        .unwrap_or_else(|| dir.join(DEPTH_TIF));
    let (w, h, depth_um) = allfocus::io::read_tiff_f32(depth_file)?;
    if (w, h) != (aif.width(), aif.height()) || height_map.len() != depth_um.len() {
        return Err(bad("aif, height and depth differ in size"));
    }
    let n = depth_um.len();
    let r = StackResult {
        width: w,
        height: h,
        planes: planes as u32,
        swing_um: swing as f32,
        planes_pushed: planes as u32,
        aif,
        index: vec![0; n],
        height_map,
        peak: vec![0; n],
        depth_um,
        confidence: vec![0.0; n],
        depth_regularized_um: Vec::new(),
        trusted: Vec::new(),
    };
    // A `--crop` result: positions go back into the reference frame.
    let crop = match &summary["alignment"]["crop"] {
        serde_json::Value::Null => None,
        rect => Some(
            serde_json::from_value::<[u32; 4]>(rect.clone())
                .ok()
                .filter(|c| (c[2], c[3]) == (w, h))
                .ok_or_else(|| bad("its crop is not the result's rectangle"))?,
        ),
    };
    Ok(from_result(&r, planes, o, um_per_px, crop))
}
