//! The library's one error type. Library code never panics on bad input; every
//! failure a caller can cause is a variant here.

use std::path::PathBuf;

/// Everything that can go wrong in allfocus, typed so callers can react.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("no frames: a focal stack needs at least one frame")]
    EmptyStack,
    #[error("frame size {got_w}x{got_h} does not match the stack's {want_w}x{want_h}")]
    SizeMismatch {
        want_w: u32,
        want_h: u32,
        got_w: u32,
        got_h: u32,
    },
    #[error("pixel format {got:?} does not match the stack's {want:?}")]
    FormatMismatch {
        want: crate::frame::PixelFormat,
        got: crate::frame::PixelFormat,
    },
    #[error("zero-sized frame ({width}x{height}): frames must be at least 1x1")]
    ZeroSize { width: u32, height: u32 },
    #[error("frame buffer holds {got} samples, {want} expected for its size and format")]
    BufferLength { want: usize, got: usize },
    #[error("invalid parameter: {0}")]
    InvalidParameter(String),
    #[error("plane index {plane} is out of range: the sweep has {planes} planes (0..{planes})")]
    PlaneOutOfRange { plane: usize, planes: usize },
    #[error("plane {0} was pushed twice in one sweep")]
    DuplicatePlane(usize),
    #[error("sweep incomplete: {pushed} of {planes} planes were pushed before finish()")]
    IncompleteSweep { pushed: usize, planes: usize },
    #[error("cannot read {path}: {message}")]
    Decode { path: PathBuf, message: String },
    #[error("unsupported image {path}: {message}")]
    Unsupported { path: PathBuf, message: String },
    #[error("I/O error on {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("no GPU adapter found{0}")]
    NoAdapter(String),
    #[error("GPU error: {0}")]
    Gpu(String),
    #[error("{what} needs {bytes} bytes, beyond the device limit of {limit} bytes")]
    DeviceLimit {
        what: String,
        bytes: u64,
        limit: u64,
    },
    /// The acquisition pipeline ([`crate::acquire::Pipeline`]) was closed, or
    /// its worker thread ended; it accepts no more frames.
    #[error("acquisition pipeline stopped: {0}")]
    Stopped(String),
    /// Localisation found no object of the kind asked for (no finger in
    /// view, a circle cut by the border, too few lines): a result, not a
    /// guess.
    #[error("not found: {0}")]
    NotFound(String),
    /// A device of the rig (focus drive, camera, piezo, stage) failed or did
    /// not do what it was told (a piezo that does not move, a tip lost from
    /// view).
    #[error("device error: {0}")]
    Device(String),
}

/// Shorthand used across the crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }
}
