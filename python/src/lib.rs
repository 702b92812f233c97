//! `allfocus._allfocus`: the native half of the Python package (PyO3 +
//! rust-numpy). The Python half (python/allfocus/__init__.py) checks and
//! normalises arguments; this module borrows numpy buffers without copying,
//! releases the GIL while Rust computes, and turns every library error (and
//! any panic) into a Python exception.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::PathBuf;

use allfocus::align::{AlignMode, AlignModel, AlignOptions};
use allfocus::depth::{DepthFilter, DepthFilterParams};
use allfocus::focus::{FocusMeasure, FocusParams};
use allfocus::frame::{Frame, FrameView, PixelFormat, PixelSlice, Pixels};
use allfocus::fusion::Fusion;
use allfocus::io::DiscoverOptions;
use allfocus::pipeline::{self, Frames, InputInfo, StackOptions, Stacked};
use allfocus::{Error, StackConfig, StackResult};
use numpy::{PyArray1, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::exceptions::{PyFileNotFoundError, PyOSError, PyRuntimeError, PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

mod locate;
mod sim;

/// A library error as the Python exception of its kind, with its message.
pub(crate) fn py_err(e: Error) -> PyErr {
    let msg = e.to_string();
    match e {
        Error::Io { source, .. } if source.kind() == std::io::ErrorKind::NotFound => {
            PyFileNotFoundError::new_err(msg)
        }
        Error::Io { .. } | Error::Decode { .. } | Error::Unsupported { .. } => {
            PyOSError::new_err(msg)
        }
        Error::NoAdapter(_)
        | Error::Gpu(_)
        | Error::DeviceLimit { .. }
        | Error::Stopped(_)
        | Error::Device(_) => PyRuntimeError::new_err(msg),
        _ => PyValueError::new_err(msg),
    }
}

/// Runs `f` without the GIL, a panic becoming a `RuntimeError`.
pub(crate) fn compute<T: Send>(
    py: Python<'_>,
    f: impl FnOnce() -> allfocus::Result<T> + Send,
) -> PyResult<T> {
    py.detach(|| catch_unwind(AssertUnwindSafe(f)))
        .map_err(|p| {
            let why = p
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_else(|| "unknown".into());
            PyRuntimeError::new_err(format!("internal error (panic): {why}"))
        })?
        .map_err(py_err)
}

/// A string option parsed as the library's enum (its serde names, which are
/// the command line's values).
pub(crate) fn parse_enum<T: serde::de::DeserializeOwned>(what: &str, s: &str) -> PyResult<T> {
    serde_json::from_value(serde_json::Value::String(s.to_string()))
        .map_err(|_| PyValueError::new_err(format!("invalid {what}: {s:?}")))
}

fn get<'py, T: FromPyObjectOwned<'py>>(
    opts: &Bound<'py, PyDict>,
    key: &str,
) -> PyResult<Option<T>> {
    match opts.get_item(key)? {
        Some(v) if !v.is_none() => Ok(Some(
            v.extract::<T>()
                .map_err(Into::<PyErr>::into)
                .map_err(|e: PyErr| {
                    PyTypeError::new_err(format!("{key}: {}", e.value(opts.py())))
                })?,
        )),
        _ => Ok(None),
    }
}

/// The stacking options from the Python keyword arguments (already checked
/// for unknown names); absent ones take the command's defaults.
fn stack_options(opts: &Bound<'_, PyDict>) -> PyResult<(StackOptions, DiscoverOptions)> {
    let mut o = StackOptions::default();
    if let Some(b) = get::<String>(opts, "backend")? {
        o.backend = parse_enum("backend", &b)?;
    }
    let focus = FocusParams::default();
    o.focus = FocusParams {
        dispersion_radius: get(opts, "dispersion_radius")?.unwrap_or(focus.dispersion_radius),
        area_radius: get(opts, "area_radius")?.unwrap_or(focus.area_radius),
    };
    if let Some(m) = get::<String>(opts, "measure")? {
        o.measure = m
            .parse::<FocusMeasure>()
            .map_err(|e| PyValueError::new_err(e.to_string()))?;
    }
    o.swing_um = get(opts, "swing_um")?;
    o.descending = get(opts, "descending")?.unwrap_or(false);
    o.align = AlignOptions {
        mode: match get::<String>(opts, "align")? {
            Some(s) => parse_enum::<AlignMode>("align", &s)?,
            None => AlignMode::default(),
        },
        model: match get::<String>(opts, "align_model")? {
            Some(s) => parse_enum::<AlignModel>("align_model", &s)?,
            None => AlignModel::default(),
        },
        reference: get(opts, "align_reference")?,
        exposure: get(opts, "align_exposure")?.unwrap_or(false),
    };
    o.crop = get(opts, "crop")?.unwrap_or(false);
    if let Some(s) = get::<String>(opts, "depth_filter")? {
        o.depth_filter = parse_enum::<DepthFilter>("depth_filter", &s)?;
    }
    o.depth_params = DepthFilterParams {
        halo_radius_px: get(opts, "halo_radius")?
            .unwrap_or(DepthFilterParams::default().halo_radius_px),
        ..Default::default()
    };
    if let Some(s) = get::<String>(opts, "fusion")? {
        o.fusion = parse_enum::<Fusion>("fusion", &s)?;
    }
    if let Some(name) = get::<String>(opts, "adapter")? {
        allfocus::gpu::select_adapter(&name).map_err(py_err)?;
    }
    let discovery = DiscoverOptions {
        all_files: get(opts, "all_files")?.unwrap_or(false),
        series: get(opts, "series")?,
        strict: get(opts, "strict")?.unwrap_or(false),
    };
    Ok((o, discovery))
}

/// A numpy frame, borrowed read-only for the call.
enum Held<'py> {
    U8(PyReadonlyArrayDyn<'py, u8>),
    U16(PyReadonlyArrayDyn<'py, u16>),
}

fn hold<'py>(obj: &Bound<'py, PyAny>, what: &str) -> PyResult<Held<'py>> {
    if let Ok(a) = obj.extract::<PyReadonlyArrayDyn<'py, u8>>() {
        return Ok(Held::U8(a));
    }
    if let Ok(a) = obj.extract::<PyReadonlyArrayDyn<'py, u16>>() {
        return Ok(Held::U16(a));
    }
    Err(PyTypeError::new_err(format!(
        "{what} must be a uint8 or uint16 numpy array"
    )))
}

/// The frame view of a held array: (Y, X) grey or (Y, X, 3) RGB (uint8),
/// C-contiguous.
fn view_of<'a>(h: &'a Held<'_>, what: &str) -> PyResult<FrameView<'a>> {
    let shape = match h {
        Held::U8(a) => a.shape().to_vec(),
        Held::U16(a) => a.shape().to_vec(),
    };
    let (y, x, rgb) = match shape.as_slice() {
        [y, x] => (*y, *x, false),
        [y, x, 3] => (*y, *x, true),
        s => {
            return Err(PyValueError::new_err(format!(
                "{what} has shape {s:?}: a frame is (Y, X) or (Y, X, 3)"
            )))
        }
    };
    let dim = |v: usize| {
        u32::try_from(v).map_err(|_| PyValueError::new_err(format!("{what}: {v} px is too large")))
    };
    let (w, hgt) = (dim(x)?, dim(y)?);
    let contiguous = |e| PyValueError::new_err(format!("{what} is not C-contiguous: {e}"));
    let pixels = match (h, rgb) {
        (Held::U8(a), false) => PixelSlice::Gray8(a.as_slice().map_err(contiguous)?),
        (Held::U8(a), true) => PixelSlice::Rgb8(a.as_slice().map_err(contiguous)?),
        (Held::U16(a), false) => PixelSlice::Gray16(a.as_slice().map_err(contiguous)?),
        (Held::U16(_), true) => {
            return Err(PyValueError::new_err(format!(
                "{what}: RGB frames must be uint8"
            )))
        }
    };
    FrameView::new(w, hgt, pixels).map_err(py_err)
}

/// One output as a numpy array of `shape`, or `None` when empty.
fn array<'py, T: numpy::Element + Clone>(
    py: Python<'py>,
    v: &[T],
    shape: &[usize],
) -> PyResult<Option<Py<PyAny>>> {
    if v.is_empty() {
        return Ok(None);
    }
    let a = PyArray1::from_slice(py, v).reshape(shape)?;
    Ok(Some(a.into_any().unbind()))
}

fn frame_array(py: Python<'_>, f: &Frame) -> PyResult<Py<PyAny>> {
    let (w, h) = (f.width() as usize, f.height() as usize);
    let a = match f.pixels() {
        Pixels::Gray8(v) => array(py, v, &[h, w])?,
        Pixels::Gray16(v) => array(py, v, &[h, w])?,
        Pixels::Rgb8(v) => array(py, v, &[h, w, 3])?,
    };
    Ok(a.unwrap_or_else(|| py.None()))
}

fn json_loads(py: Python<'_>, text: &str) -> PyResult<Py<PyAny>> {
    Ok(py.import("json")?.call_method1("loads", (text,))?.unbind())
}

/// The result of one sweep: the outputs of `allfocus stack` as numpy arrays
/// (made on first access), its summary, and `save`.
#[pyclass(name = "StackResult", module = "allfocus._allfocus", frozen)]
pub struct PyStackResult {
    stacked: std::sync::Mutex<Stacked>,
}

impl PyStackResult {
    pub(crate) fn new(stacked: Stacked) -> Self {
        PyStackResult {
            stacked: std::sync::Mutex::new(stacked),
        }
    }

    pub(crate) fn with<T>(&self, f: impl FnOnce(&mut Stacked) -> T) -> T {
        let mut g = self.stacked.lock().unwrap_or_else(|p| p.into_inner());
        f(&mut g)
    }
}

fn shape(r: &StackResult) -> [usize; 2] {
    [r.height as usize, r.width as usize]
}

#[pymethods]
impl PyStackResult {
    /// The All-In-Focus image, in the input's dtype: (Y, X) or (Y, X, 3).
    #[getter]
    fn aif(&self, py: Python<'_>) -> PyResult<Py<PyAny>> {
        self.with(|s| frame_array(py, &s.result.aif))
    }

    /// k*, the sharpest plane of every pixel (uint16; index.png).
    #[getter]
    fn index(&self, py: Python<'_>) -> PyResult<Py<PyAny>> {
        self.with(|s| array(py, &s.result.index, &shape(&s.result)))
            .map(|a| a.unwrap_or_else(|| py.None()))
    }

    /// HEIGHT = floor(256·k*/N) (uint8; height.png).
    #[getter]
    fn height(&self, py: Python<'_>) -> PyResult<Py<PyAny>> {
        self.with(|s| array(py, &s.result.height_map, &shape(&s.result)))
            .map(|a| a.unwrap_or_else(|| py.None()))
    }

    /// Depth above plane 0 in µm (float32; depth.tif: regularised unless
    /// depth_filter="none").
    #[getter]
    fn depth_um(&self, py: Python<'_>) -> PyResult<Py<PyAny>> {
        self.with(|s| array(py, s.result.best_depth_um(), &shape(&s.result)))
            .map(|a| a.unwrap_or_else(|| py.None()))
    }

    /// The paper's per-pixel depth in µm (depth_raw.tif), or None without
    /// the depth filter (depth_um is then that depth).
    #[getter]
    fn depth_raw_um(&self, py: Python<'_>) -> PyResult<Py<PyAny>> {
        self.with(|s| {
            if s.result.depth_regularized_um.is_empty() {
                return Ok(None);
            }
            array(py, &s.result.depth_um, &shape(&s.result))
        })
        .map(|a| a.unwrap_or_else(|| py.None()))
    }

    /// Where the depth is trusted (bool; mask.png), or None without the
    /// depth filter.
    #[getter]
    fn mask(&self, py: Python<'_>) -> PyResult<Py<PyAny>> {
        self.with(|s| array(py, &s.result.trusted, &shape(&s.result)))
            .map(|a| a.unwrap_or_else(|| py.None()))
    }

    /// The confidence of the focus peak in [0, 1) (float32; confidence.tif).
    #[getter]
    fn confidence(&self, py: Python<'_>) -> PyResult<Py<PyAny>> {
        self.with(|s| array(py, &s.result.confidence, &shape(&s.result)))
            .map(|a| a.unwrap_or_else(|| py.None()))
    }

    /// The maximal focus value of every pixel (uint32).
    #[getter]
    fn peak(&self, py: Python<'_>) -> PyResult<Py<PyAny>> {
        self.with(|s| array(py, &s.result.peak, &shape(&s.result)))
            .map(|a| a.unwrap_or_else(|| py.None()))
    }

    /// The depth in colour (uint8 RGB; depth_color.png).
    #[getter]
    fn depth_color(&self, py: Python<'_>) -> PyResult<Py<PyAny>> {
        let f = self
            .with(|s| allfocus::output::depth_color(&s.result))
            .map_err(py_err)?;
        frame_array(py, &f)
    }

    /// SWING of the sweep in µm.
    #[getter]
    fn swing_um(&self) -> f32 {
        self.with(|s| s.result.swing_um)
    }

    /// The number of planes N.
    #[getter]
    fn planes(&self) -> u32 {
        self.with(|s| s.result.planes)
    }

    /// The z-stack's metadata: {"plane_um": …, "um_per_px": …} (None where
    /// the file is silent; ImageJ and OME-TIFF stacks).
    #[getter]
    fn metadata(&self, py: Python<'_>) -> PyResult<Py<PyAny>> {
        let text = self
            .with(|s| serde_json::to_string(&s.metadata))
            .map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
        json_loads(py, &text)
    }

    /// summary.json's content as a dict.
    #[getter]
    fn summary(&self, py: Python<'_>) -> PyResult<Py<PyAny>> {
        let text = self
            .with(|s| serde_json::to_string(&s.summary))
            .map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
        json_loads(py, &text)
    }

    /// align.json's content as a dict, or None when nothing was aligned.
    #[getter]
    fn alignment(&self, py: Python<'_>) -> PyResult<Py<PyAny>> {
        let text = self
            .with(|s| s.alignment.as_ref().map(serde_json::to_string))
            .transpose()
            .map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
        match text {
            Some(t) => json_loads(py, &t),
            None => Ok(py.None()),
        }
    }

    /// Writes what `allfocus stack` writes into `dir` (created if missing),
    /// through the library's writer; returns the paths written.
    fn save(&self, py: Python<'_>, dir: PathBuf) -> PyResult<Vec<String>> {
        let files = compute(py, || self.with(|s| s.save(&dir)))?;
        Ok(files.iter().map(|p| p.display().to_string()).collect())
    }
}

/// Stacks numpy frames (a list of (Y, X) / (Y, X, 3) arrays, input order).
#[pyfunction]
fn stack_arrays(
    py: Python<'_>,
    frames: &Bound<'_, PyList>,
    opts: &Bound<'_, PyDict>,
) -> PyResult<PyStackResult> {
    let (o, _) = stack_options(opts)?;
    let held = frames
        .iter()
        .enumerate()
        .map(|(i, f)| hold(&f, &format!("frame {i}")))
        .collect::<PyResult<Vec<_>>>()?;
    let views = held
        .iter()
        .enumerate()
        .map(|(i, h)| view_of(h, &format!("frame {i}")))
        .collect::<PyResult<Vec<_>>>()?;
    let info = InputInfo {
        labels: (0..views.len()).map(|i| format!("frame {i}")).collect(),
        ..Default::default()
    };
    let stacked = compute(py, || {
        pipeline::stack_frames(Frames::Views(&views), info, &o)
    })?;
    Ok(PyStackResult::new(stacked))
}

/// Stacks files, a folder or a multi-page TIFF as `allfocus stack` does (a
/// folder `allfocus simulate` wrote included).
#[pyfunction]
fn stack_paths(
    py: Python<'_>,
    paths: Vec<PathBuf>,
    opts: &Bound<'_, PyDict>,
) -> PyResult<PyStackResult> {
    let (mut o, discovery) = stack_options(opts)?;
    let stacked = compute(py, move || {
        let inputs = match simulated_stack(&paths)? {
            Some((frames, truth)) => {
                o.descending ^= truth.direction == allfocus::sim::Direction::Down;
                o.swing_um = o.swing_um.or(Some(truth.swing_um as f32));
                frames
            }
            None => paths,
        };
        // An ImageJ or OME-TIFF z-stack's plane step and pixel size.
        let meta = allfocus::io::stack_metadata(&inputs)?;
        if o.swing_um.is_none() {
            o.swing_um = allfocus::io::metadata_swing_um(&inputs)?;
        }
        let (frames, info) = pipeline::load_inputs(&inputs, &discovery)?;
        let mut s = pipeline::stack_frames(Frames::Owned(&frames), info, &o)?;
        s.metadata = meta;
        Ok(s)
    })?;
    Ok(PyStackResult::new(stacked))
}

/// The frames of files, a folder or a multi-page TIFF as one (Z, Y, X[, 3])
/// array in input order, and the z-stack's metadata ({"plane_um",
/// "um_per_px"}).
#[pyfunction]
fn load(
    py: Python<'_>,
    paths: Vec<PathBuf>,
    opts: &Bound<'_, PyDict>,
) -> PyResult<(Py<PyAny>, Py<PyAny>)> {
    let (_, discovery) = stack_options(opts)?;
    let (frames, meta) = compute(py, move || {
        let inputs = match simulated_stack(&paths)? {
            Some((frames, _)) => frames,
            None => paths,
        };
        let meta = allfocus::io::stack_metadata(&inputs)?;
        Ok((pipeline::load_inputs(&inputs, &discovery)?.0, meta))
    })?;
    let arrays = frames
        .iter()
        .map(|f| frame_array(py, f))
        .collect::<PyResult<Vec<_>>>()?;
    let stacked = py
        .import("numpy")?
        .call_method1("stack", (arrays,))?
        .unbind();
    let meta = serde_json::to_string(&meta).map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
    Ok((stacked, json_loads(py, &meta)?))
}

/// The frame files and truth of a folder `allfocus simulate` wrote, as the
/// command reads it.
pub(crate) use allfocus::sim::simulated_stack;

/// A streaming stacker: push frames as they arrive, finish the sweep,
/// start the next.
#[pyclass(module = "allfocus._allfocus", frozen)]
pub struct Stacker {
    inner: std::sync::Mutex<StackerInner>,
}

struct StackerInner {
    stacker: allfocus::Stacker,
    opts: StackOptions,
    /// The frames of the sweep, kept for fusion="depth".
    kept: Vec<(Frame, usize)>,
}

impl Stacker {
    fn with<T>(&self, f: impl FnOnce(&mut StackerInner) -> T) -> T {
        let mut g = self.inner.lock().unwrap_or_else(|p| p.into_inner());
        f(&mut g)
    }
}

fn format_of(name: &str) -> PyResult<PixelFormat> {
    match name {
        "gray8" => Ok(PixelFormat::Gray8),
        "gray16" => Ok(PixelFormat::Gray16),
        "rgb8" => Ok(PixelFormat::Rgb8),
        _ => Err(PyValueError::new_err(format!(
            "invalid format: {name:?} (gray8, gray16 or rgb8)"
        ))),
    }
}

#[pymethods]
impl Stacker {
    /// Stacker(width, height, planes, format, opts): see allfocus.Stacker.
    #[new]
    fn new(
        py: Python<'_>,
        width: u32,
        height: u32,
        planes: usize,
        format: &str,
        opts: &Bound<'_, PyDict>,
    ) -> PyResult<Self> {
        let (o, _) = stack_options(opts)?;
        pipeline::check_options(&o).map_err(py_err)?;
        let config = StackConfig::new(width, height, format_of(format)?, planes)
            .with_swing(o.swing_um.unwrap_or(planes as f32))
            .with_focus(o.focus)
            .with_measure(o.measure);
        let backend = o.backend;
        let stacker = compute(py, move || allfocus::Stacker::new(config, backend))?;
        Ok(Stacker {
            inner: std::sync::Mutex::new(StackerInner {
                stacker,
                opts: o,
                kept: Vec::new(),
            }),
        })
    }

    /// Pushes the frame taken at focal plane `plane` (0 <= plane < planes).
    fn push(&self, py: Python<'_>, frame: &Bound<'_, PyAny>, plane: usize) -> PyResult<()> {
        let held = hold(frame, "frame")?;
        let view = view_of(&held, "frame")?;
        compute(py, || {
            self.with(|s| {
                s.stacker.push(view, plane)?;
                if s.opts.fusion == Fusion::Depth {
                    s.kept.push((view.to_frame(), plane));
                }
                Ok(())
            })
        })
    }

    /// Planes pushed in the current sweep.
    #[getter]
    fn planes_pushed(&self) -> usize {
        self.with(|s| s.stacker.planes_pushed())
    }

    /// The backend chosen: "cpu" or "gpu".
    #[getter]
    fn backend(&self) -> &'static str {
        self.with(|s| pipeline::backend_name(s.stacker.backend().backend))
    }

    /// Ends the sweep and returns its result; the stacker is ready for the
    /// next sweep.
    fn finish(&self, py: Python<'_>) -> PyResult<PyStackResult> {
        let stacked = compute(py, || {
            self.with(|s| {
                let kept = std::mem::take(&mut s.kept);
                pipeline::finish_streamed(&mut s.stacker, &s.opts, kept)
            })
        })?;
        Ok(PyStackResult::new(stacked))
    }
}

#[pymodule]
fn _allfocus(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", allfocus::VERSION)?;
    m.add_class::<PyStackResult>()?;
    m.add_class::<Stacker>()?;
    m.add_function(wrap_pyfunction!(stack_arrays, m)?)?;
    m.add_function(wrap_pyfunction!(stack_paths, m)?)?;
    m.add_function(wrap_pyfunction!(load, m)?)?;
    m.add_function(wrap_pyfunction!(sim::simulate, m)?)?;
    m.add_function(wrap_pyfunction!(locate::locate_result, m)?)?;
    m.add_function(wrap_pyfunction!(locate::locate_paths, m)?)?;
    Ok(())
}
