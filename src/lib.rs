//! # allfocus
//!
//! Real-time All-In-Focus (AIF) imaging and 3D micro-object localisation for
//! micromanipulation under the microscope, on wgpu and on a fast CPU path that
//! gives the same answer.
//!
//! A sweep of frames taken at consecutive focal planes becomes an AIF image and
//! a HEIGHT map (paper B, Nguyen et al., Eq. 1–3) by the Image Quality Measure
//! (paper A, Hatta et al., Eq. 1) and a running max-focus selection:
//!
//! ```
//! use allfocus::{Backend, Frame, PixelFormat, StackConfig, Stacker};
//! let config = StackConfig::new(64, 48, PixelFormat::Gray8, 3).with_swing(6.0);
//! let mut stacker = Stacker::new(config, Backend::Cpu)?;
//! for plane in 0..3 {
//!     let frame = Frame::gray8(64, 48, vec![(plane * 40) as u8; 64 * 48])?;
//!     stacker.push(&frame, plane)?;
//! }
//! let result = stacker.finish()?;
//! assert_eq!(result.index.len(), 64 * 48);
//! # Ok::<(), allfocus::Error>(())
//! ```

pub mod acquire;
pub mod align;
mod buf;
pub mod control;
pub mod depth;
pub mod error;
pub mod eval;
pub mod ffi;
pub mod focus;
pub mod frame;
pub mod fusion;
pub mod gpu;
pub mod hand;
pub mod io;
pub mod locate;
pub mod output;
pub mod pipeline;
mod pool;
pub mod sim;
mod simd;
pub mod stack;
pub mod verify;
pub mod vision;

pub use error::{Error, Result};

/// The crate's version (the Python package's `__version__`).
pub const VERSION: &str = env!("CARGO_PKG_VERSION");
pub use focus::FocusParams;
pub use frame::{Frame, FrameView, PixelFormat, PixelSlice, Pixels};
pub use stack::{Backend, BackendChoice, StackConfig, StackResult, Stacker};
