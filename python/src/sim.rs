//! `simulate`: a rendered focal stack and its ground truth.

use allfocus::sim::{self, Direction, Scene, SimConfig};
use numpy::{PyArray1, PyArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::{compute, frame_array, json_loads, parse_enum, py_err};

/// Renders a simulated stack: (frames in file order as one (Z, Y, X[, 3])
/// array, truth.json's dict with `aif`, `depth_um` and `depth_mask` arrays).
#[pyfunction]
#[pyo3(signature = (scene, seed, opts))]
pub fn simulate(
    py: Python<'_>,
    scene: &str,
    seed: u64,
    opts: &Bound<'_, PyDict>,
) -> PyResult<(Py<PyAny>, Py<PyAny>)> {
    let scene: Scene = scene
        .parse()
        .map_err(|_| PyValueError::new_err(format!("invalid scene: {scene:?}")))?;
    let mut c = SimConfig::for_scene(scene);
    c.seed = seed;
    let get = |k: &str| opts.get_item(k).ok().flatten().filter(|v| !v.is_none());
    if let Some(v) = get("width") {
        c.width = v.extract()?;
    }
    if let Some(v) = get("height") {
        c.height = v.extract()?;
    }
    if let Some(v) = get("swing_um") {
        c.swing_um = v.extract()?;
    }
    if let Some(v) = get("frame") {
        c.frame = v.extract()?;
    }
    if let Some(v) = get("bit_depth") {
        c.bit_depth = v.extract()?;
    }
    if let Some(v) = get("direction") {
        c.direction = parse_enum::<Direction>("direction", &v.extract::<String>()?)?;
    }
    if let Some(v) = get("vibration_um") {
        c.vibration_um = v.extract()?;
    }
    if let Some(v) = get("sphere_diameter_um") {
        c.sphere_diameter_um = Some(v.extract()?);
    }
    if let Some(v) = get("pipette") {
        c.pipette = v.extract()?;
    }
    if let Some(v) = get("noise") {
        c.noise = v.extract()?;
    }
    let motion: [f64; 3] = [
        get("breathing")
            .map(|v| v.extract())
            .transpose()?
            .unwrap_or(0.0),
        get("drift")
            .map(|v| v.extract())
            .transpose()?
            .unwrap_or(0.0),
        get("rotation")
            .map(|v| v.extract())
            .transpose()?
            .unwrap_or(0.0),
    ];
    for (name, v, limit) in [
        ("breathing", motion[0], 10.0),
        ("drift", motion[1], 100.0),
        ("rotation", motion[2], 10.0),
    ] {
        if !(v.is_finite() && v.abs() <= limit) {
            return Err(PyValueError::new_err(format!(
                "{name} must be within ±{limit}, got {v}"
            )));
        }
    }
    c.validate().map_err(py_err)?;
    let stack = compute(py, move || {
        let mut stack = sim::render(&c)?;
        if motion.iter().any(|&m| m != 0.0) {
            sim::apply_motion(&mut stack, motion[0], motion[1], motion[2])?;
        }
        Ok(stack)
    })?;
    let t = &stack.truth;
    let (w, h) = (t.width as usize, t.height as usize);
    let frames = stack
        .frames
        .iter()
        .map(|f| frame_array(py, f))
        .collect::<PyResult<Vec<_>>>()?;
    let frames = py
        .import("numpy")?
        .call_method1("stack", (frames,))?
        .unbind();
    let truth = json_loads(py, &t.to_json())?;
    let d = truth.bind(py).cast::<PyDict>()?.clone();
    d.set_item("aif", frame_array(py, &t.aif)?)?;
    d.set_item(
        "depth_um",
        PyArray1::from_slice(py, &t.depth_um).reshape([h, w])?,
    )?;
    d.set_item(
        "depth_mask",
        PyArray1::from_slice(py, &t.depth_mask).reshape([h, w])?,
    )?;
    Ok((frames, truth))
}
