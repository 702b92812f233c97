//! A calibrated alignment table: one sweep's per-plane transforms, saved
//! once (`allfocus align --calibrate`) and applied by plane to every later
//! sweep while streaming (`live --align-table`, [`crate::acquire`], the C
//! ABI). An objective's focus breathing repeats from sweep to sweep, so the
//! estimate need not run in real time.
//!
//! The file (`table.json`) holds the format name and version, N, the frame
//! size, the model, the reference plane and plane k's 2×3 matrix (reference
//! pixel → frame pixel, [`super::Transform`]) at index k. Loading checks all
//! of it; [`AlignTable::check`] checks it against a stack's N and size.
//! Output pixels that a plane's frame does not cover repeat the frame's
//! border, as [`super::warp`] does everywhere.

use std::path::Path;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::warp::{Tables, WarpParams};
use super::{AlignModel, AlignOptions, Alignment, Transform};
use crate::error::{Error, Result};
use crate::frame::Frame;
use crate::io::{self, Staged};
use crate::stack::StackConfig;

/// The `format` field of a table file.
pub const FORMAT: &str = "allfocus-align-table";
/// The version of the table file this library writes and reads.
pub const VERSION: u32 = 1;

/// The file's content, as written.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct TableFile {
    format: String,
    version: u32,
    planes: usize,
    width: u32,
    height: u32,
    model: AlignModel,
    reference: usize,
    /// Plane k's matrix at index k.
    matrices: Vec<[[f64; 3]; 2]>,
}

/// Per-plane transforms and their warp tables, ready for streaming.
#[derive(Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "TableFile", into = "TableFile")]
pub struct AlignTable {
    model: AlignModel,
    reference: usize,
    width: u32,
    height: u32,
    transforms: Vec<Transform>,
    tables: Vec<Tables>,
}

impl std::fmt::Debug for AlignTable {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("AlignTable")
            .field("planes", &self.planes())
            .field("width", &self.width)
            .field("height", &self.height)
            .field("model", &self.model)
            .field("reference", &self.reference)
            .finish_non_exhaustive()
    }
}

impl AlignTable {
    /// A table of plane k ↦ `transforms[k]` for `width`×`height` frames.
    /// Errors: no planes, a zero size, a reference outside the planes, a
    /// non-finite or degenerate matrix, or one that maps too far to warp.
    pub fn new(
        model: AlignModel,
        reference: usize,
        width: u32,
        height: u32,
        transforms: Vec<Transform>,
    ) -> Result<Self> {
        let planes = transforms.len();
        if planes == 0 {
            return Err(Error::EmptyStack);
        }
        if width == 0 || height == 0 {
            return Err(Error::ZeroSize { width, height });
        }
        if reference >= planes {
            return Err(Error::PlaneOutOfRange {
                plane: reference,
                planes,
            });
        }
        let params = WarpParams {
            width,
            height,
            src_width: width,
            src_height: height,
        };
        let tables = transforms
            .iter()
            .enumerate()
            .map(|(k, t)| {
                let [[a, b, _], [d, e, _]] = t.m;
                let det = a * e - b * d;
                if !t.is_finite() || det.abs() <= 1e-9 {
                    return Err(Error::InvalidParameter(format!(
                        "alignment table: plane {k}'s matrix {:?} is not finite or not invertible",
                        t.m
                    )));
                }
                Tables::new(t, params)
            })
            .collect::<Result<_>>()?;
        Ok(AlignTable {
            model,
            reference,
            width,
            height,
            transforms,
            tables,
        })
    }

    /// The table of an estimated alignment (its planes in plane order k).
    pub fn from_alignment(a: &Alignment) -> Result<Self> {
        if let Some((k, p)) = a.planes.iter().enumerate().find(|(k, p)| p.plane != *k) {
            return Err(Error::InvalidParameter(format!(
                "alignment entry {k} is for plane {}: entries must be in plane order",
                p.plane
            )));
        }
        let transforms = (0..a.planes.len()).map(|k| a.transform(k)).collect();
        Self::new(a.model, a.reference, a.width, a.height, transforms)
    }

    /// N.
    pub fn planes(&self) -> usize {
        self.transforms.len()
    }

    pub fn width(&self) -> u32 {
        self.width
    }

    pub fn height(&self) -> u32 {
        self.height
    }

    pub fn model(&self) -> AlignModel {
        self.model
    }

    pub fn reference(&self) -> usize {
        self.reference
    }

    /// Plane k's transform (reference pixel → frame pixel); k < N.
    pub fn transform(&self, plane: usize) -> &Transform {
        &self.transforms[plane]
    }

    /// Plane k's warp tables; k < N.
    pub fn tables(&self, plane: usize) -> &Tables {
        &self.tables[plane]
    }

    /// How far plane k's transform moves a corner at most, px.
    pub fn max_corner_shift(&self, plane: usize) -> f64 {
        self.transforms[plane].max_corner_shift(self.width as f64, self.height as f64)
    }

    /// Whether the table fits a stack of `stack.planes` planes of
    /// `stack.width`×`stack.height`: an [`Error::InvalidParameter`] naming
    /// both when it does not.
    pub fn check(&self, stack: &StackConfig) -> Result<()> {
        if (self.planes(), self.width, self.height) != (stack.planes, stack.width, stack.height) {
            return Err(Error::InvalidParameter(format!(
                "the alignment table is for {} planes of {}x{}, the stack has {} planes of {}x{}",
                self.planes(),
                self.width,
                self.height,
                stack.planes,
                stack.width,
                stack.height
            )));
        }
        Ok(())
    }

    /// Reads a table file: an [`Error::Io`] if it cannot be read, an
    /// [`Error::Decode`] if it is not a valid table.
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        serde_json::from_slice(&bytes).map_err(|e| Error::Decode {
            path: path.to_path_buf(),
            message: format!("not an alignment table: {e}"),
        })
    }

    /// The table's JSON staged at `path` ([`io::commit_staged`] renames it
    /// into place).
    pub fn stage(&self, path: impl AsRef<Path>) -> Result<Staged> {
        let mut bytes = serde_json::to_vec_pretty(self)
            .map_err(|e| Error::InvalidParameter(format!("alignment table: {e}")))?;
        bytes.push(b'\n');
        io::stage_bytes(path.as_ref(), &bytes)
    }

    /// Writes the table to `path` atomically (staged, then renamed).
    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        self.stage(path)?.commit().map(|_| ())
    }
}

impl TryFrom<TableFile> for AlignTable {
    type Error = Error;
    fn try_from(f: TableFile) -> Result<Self> {
        if f.format != FORMAT || f.version != VERSION {
            return Err(Error::InvalidParameter(format!(
                "format {:?} version {}: expected {FORMAT:?} version {VERSION}",
                f.format, f.version
            )));
        }
        if f.matrices.len() != f.planes {
            return Err(Error::InvalidParameter(format!(
                "{} matrices for {} planes",
                f.matrices.len(),
                f.planes
            )));
        }
        let transforms = f.matrices.into_iter().map(|m| Transform { m }).collect();
        AlignTable::new(f.model, f.reference, f.width, f.height, transforms)
    }
}

impl From<AlignTable> for TableFile {
    fn from(t: AlignTable) -> Self {
        TableFile {
            format: FORMAT.into(),
            version: VERSION,
            planes: t.planes(),
            width: t.width,
            height: t.height,
            model: t.model,
            reference: t.reference,
            matrices: t.transforms.iter().map(|t| t.m).collect(),
        }
    }
}

/// Estimates the alignment of whole frames, `frames[i]` at plane
/// `plane_of(i)` (push order), as `allfocus align` does: each reduced by
/// [`super::reduction_for`], then [`super::estimate`]. Frames of different
/// sizes are an [`Error::SizeMismatch`].
pub fn estimate_frames(
    frames: &[Frame],
    plane_of: &dyn Fn(usize) -> usize,
    options: &AlignOptions,
) -> Result<Alignment> {
    let first = frames.first().ok_or(Error::EmptyStack)?;
    let (w, h) = (first.width(), first.height());
    if let Some(f) = frames.iter().find(|f| (f.width(), f.height()) != (w, h)) {
        return Err(Error::SizeMismatch {
            want_w: w,
            want_h: h,
            got_w: f.width(),
            got_h: f.height(),
        });
    }
    let reduction = super::reduction_for(w, h);
    let reduced: Vec<_> = frames
        .par_iter()
        .map(|f| super::reduce(f, reduction))
        .collect();
    super::estimate(&reduced, plane_of, w, h, reduction, options)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::PixelFormat;

    fn table(n: usize) -> AlignTable {
        let ts = (0..n)
            .map(|k| Transform::about(1.0 + 0.01 * k as f64, 0.0, (0.5, 0.0), (15.5, 11.5)))
            .collect();
        AlignTable::new(AlignModel::Similarity, n / 2, 32, 24, ts).unwrap()
    }

    #[test]
    fn round_trips_and_checks_the_stack() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("table.json");
        let t = table(5);
        t.save(&path).unwrap();
        let back = AlignTable::load(&path).unwrap();
        // serde_json may round the last bit of a float it parses.
        for k in 0..5 {
            assert!(
                back.transform(k)
                    .max_corner_distance(t.transform(k), 32.0, 24.0)
                    < 1e-9
            );
            assert_eq!(back.tables(k), t.tables(k));
        }
        assert_eq!(
            (back.planes(), back.reference(), back.model()),
            (5, 2, t.model())
        );
        let stack = StackConfig::new(32, 24, PixelFormat::Gray8, 5);
        back.check(&stack).unwrap();
        for bad in [
            StackConfig::new(32, 24, PixelFormat::Gray8, 6),
            StackConfig::new(33, 24, PixelFormat::Gray8, 5),
        ] {
            let e = back.check(&bad).unwrap_err();
            assert!(
                matches!(&e, Error::InvalidParameter(m) if m.contains("5 planes of 32x24")),
                "{e}"
            );
        }
    }

    #[test]
    fn corrupt_files_are_decode_errors() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.json");
        let good = serde_json::to_value(table(3)).unwrap();
        let mut cases: Vec<String> = vec!["{".into(), "[]".into(), String::new()];
        for (field, value) in [
            ("planes", serde_json::json!(4)),
            ("version", serde_json::json!(2)),
            ("format", serde_json::json!("x")),
            ("width", serde_json::json!(0)),
            ("reference", serde_json::json!(3)),
            ("matrices", serde_json::json!([[[1, 0, 0], [0, 1, 0]]])),
            (
                "matrices",
                serde_json::json!([
                    [[0, 0, 0], [0, 0, 0]],
                    [[1, 0, 0], [0, 1, 0]],
                    [[1, 0, 0], [0, 1, 0]]
                ]),
            ),
            (
                "matrices",
                serde_json::json!([
                    [[1e12, 0, 0], [0, 1, 0]],
                    [[1, 0, 0], [0, 1, 0]],
                    [[1, 0, 0], [0, 1, 0]]
                ]),
            ),
        ] {
            let mut v = good.clone();
            v[field] = value;
            cases.push(v.to_string());
        }
        // JSON has no NaN: a non-finite entry can only arrive as null.
        let mut v = good.clone();
        v["matrices"][0][0][0] = serde_json::Value::Null;
        cases.push(v.to_string());
        for text in cases {
            std::fs::write(&path, &text).unwrap();
            let e = AlignTable::load(&path).unwrap_err();
            assert!(matches!(e, Error::Decode { .. }), "{text}: {e}");
        }
        assert!(matches!(
            AlignTable::load(dir.path().join("missing.json")),
            Err(Error::Io { .. })
        ));
        let nan = vec![Transform {
            m: [[f64::NAN, 0.0, 0.0], [0.0, 1.0, 0.0]],
        }];
        assert!(AlignTable::new(AlignModel::Similarity, 0, 4, 4, nan).is_err());
    }
}
