//! Encoders: PNG and TIFF (8/16-bit grey, RGB, 32-bit float), written
//! through [`super::stage()`].

use super::staging::{stage, Staged};
use crate::error::{Error, Result};
use crate::frame::{FrameView, PixelSlice};
use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use image::{ExtendedColorType, ImageEncoder};
use std::io::{Seek, Write};
use std::path::Path;
use tiff::encoder::{colortype, TiffEncoder};
use tiff::TiffError;

pub(super) fn encode_error(path: &Path, e: image::ImageError) -> Error {
    match e {
        image::ImageError::IoError(source) => Error::io(path, source),
        other => Error::Unsupported {
            path: path.to_path_buf(),
            message: other.to_string(),
        },
    }
}

pub(super) fn tiff_write_error(path: &Path, e: TiffError) -> Error {
    match e {
        TiffError::IoError(source) => Error::io(path, source),
        other => Error::Unsupported {
            path: path.to_path_buf(),
            message: other.to_string(),
        },
    }
}

/// Stages a PNG of a frame: 8-bit grey, 16-bit grey or 8-bit RGB.
pub fn stage_png<'a>(path: impl AsRef<Path>, frame: impl Into<FrameView<'a>>) -> Result<Staged> {
    let path = path.as_ref();
    let view = frame.into();
    stage(path, |out| {
        let (bytes, color): (&[u8], _) = match view.pixels() {
            PixelSlice::Gray8(s) => (s, ExtendedColorType::L8),
            PixelSlice::Gray16(s) => (bytemuck::cast_slice(s), ExtendedColorType::L16),
            PixelSlice::Rgb8(s) => (s, ExtendedColorType::Rgb8),
        };
        // Paeth on every row: within 3 % of the adaptive choice's size on
        // the AIF, HEIGHT and index maps of a 512² stack, and 12–32 % faster
        // to encode (one filter a row to try, not five).
        PngEncoder::new_with_quality(out, CompressionType::Fast, FilterType::Paeth)
            .write_image(bytes, view.width(), view.height(), color)
            .map_err(|e| encode_error(path, e))
    })
}

/// Writes a PNG of a frame atomically, see [`stage_png`].
pub fn write_png<'a>(path: impl AsRef<Path>, frame: impl Into<FrameView<'a>>) -> Result<()> {
    stage_png(path, frame)?.commit().map(|_| ())
}

pub(super) fn tiff_page_write<W: Write + Seek>(
    enc: &mut TiffEncoder<W>,
    view: FrameView<'_>,
) -> std::result::Result<(), TiffError> {
    let (w, h) = (view.width(), view.height());
    match view.pixels() {
        PixelSlice::Gray8(s) => enc.write_image::<colortype::Gray8>(w, h, s),
        PixelSlice::Gray16(s) => enc.write_image::<colortype::Gray16>(w, h, s),
        PixelSlice::Rgb8(s) => enc.write_image::<colortype::RGB8>(w, h, s),
    }
}

/// Stages an uncompressed TIFF of a frame (8/16-bit grey or 8-bit RGB).
pub fn stage_tiff<'a>(path: impl AsRef<Path>, frame: impl Into<FrameView<'a>>) -> Result<Staged> {
    write_pages_staged(path.as_ref(), std::iter::once(frame.into()))
}

/// Writes a TIFF of a frame atomically, see [`stage_tiff`].
pub fn write_tiff<'a>(path: impl AsRef<Path>, frame: impl Into<FrameView<'a>>) -> Result<()> {
    stage_tiff(path, frame)?.commit().map(|_| ())
}

/// Writes a multi-page TIFF, one page per frame, atomically.
pub fn write_multipage_tiff<'a>(
    path: impl AsRef<Path>,
    pages: impl IntoIterator<Item = FrameView<'a>>,
) -> Result<()> {
    write_pages_staged(path.as_ref(), pages.into_iter())?
        .commit()
        .map(|_| ())
}

pub(super) fn write_pages_staged<'a>(
    path: &Path,
    pages: impl Iterator<Item = FrameView<'a>>,
) -> Result<Staged> {
    stage(path, |out| {
        let mut enc = TiffEncoder::new(out).map_err(|e| tiff_write_error(path, e))?;
        let mut any = false;
        for page in pages {
            tiff_page_write(&mut enc, page).map_err(|e| tiff_write_error(path, e))?;
            any = true;
        }
        if any {
            Ok(())
        } else {
            Err(Error::EmptyStack)
        }
    })
}

/// Stages a 32-bit float grey TIFF (depth in µm, confidence).
pub fn stage_tiff_f32(
    path: impl AsRef<Path>,
    width: u32,
    height: u32,
    data: &[f32],
) -> Result<Staged> {
    let path = path.as_ref();
    if width == 0 || height == 0 {
        return Err(Error::ZeroSize { width, height });
    }
    let want = width as usize * height as usize;
    if data.len() != want {
        return Err(Error::BufferLength {
            want,
            got: data.len(),
        });
    }
    stage(path, |out| {
        TiffEncoder::new(out)
            .and_then(|mut enc| enc.write_image::<colortype::Gray32Float>(width, height, data))
            .map_err(|e| tiff_write_error(path, e))
    })
}

/// Writes a 32-bit float grey TIFF atomically, see [`stage_tiff_f32`].
pub fn write_tiff_f32(path: impl AsRef<Path>, width: u32, height: u32, data: &[f32]) -> Result<()> {
    stage_tiff_f32(path, width, height, data)?
        .commit()
        .map(|_| ())
}
