//! Decoding image files into frames: TIFF through the `tiff` crate, PNG
//! through [`super::png_fast`] first, the rest through `image` (see the
//! [module doc](super)).

use super::png_fast;
use crate::error::{Error, Result};
use crate::frame::Frame;
use std::fs::File;
use std::io::{BufReader, Cursor, Read, Seek};
use std::path::Path;
use tiff::decoder::{Decoder as TiffDecoder, DecodingResult};
use tiff::{ColorType as TiffColor, TiffError};

pub(super) fn is_tiff(head: &[u8]) -> bool {
    // Classic TIFF (42) and BigTIFF (43), both byte orders.
    matches!(
        head.get(..4),
        Some(b"II*\0") | Some(b"MM\0*") | Some(b"II+\0") | Some(b"MM\0+")
    )
}

pub(super) fn file_is_tiff(path: &Path) -> Result<bool> {
    let mut head = [0u8; 4];
    let mut file = File::open(path).map_err(|e| Error::io(path, e))?;
    let mut got = 0;
    while got < head.len() {
        match file.read(&mut head[got..]) {
            Ok(0) => break,
            Ok(n) => got += n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(Error::io(path, e)),
        }
    }
    Ok(is_tiff(&head[..got]))
}

/// Reads one image file into a frame (the first page of a TIFF).
pub fn read_image(path: impl AsRef<Path>) -> Result<Frame> {
    read_frame(path.as_ref(), Vec::new(), false)
}

/// Buffers a decoding thread keeps from one file to the next (the file's
/// bytes, the PNG decoder's), so that a stack's frames reuse their pages.
#[derive(Default)]
pub(super) struct Scratch {
    pub(super) file: Vec<u8>,
    pub(super) png: png_fast::Scratch,
}

/// A thread keeps no buffer larger than this between files (a 2048² RGB
/// frame's rows are 12 MiB).
pub(super) const MAX_KEPT_SCRATCH: usize = 16 << 20;

thread_local! {
    static SCRATCH: std::cell::RefCell<Scratch> = std::cell::RefCell::default();
}

/// Reads and decodes `path` with this thread's [`Scratch`]; `reuse` may
/// become the frame's pixels (see [`png_fast::decode_with`]).
pub(super) fn read_frame(path: &Path, reuse: Vec<u8>, single_page: bool) -> Result<Frame> {
    // Taken out rather than borrowed: a decoder that ran other pool jobs
    // (one of them a decode) would find the cell borrowed.
    let mut scratch = SCRATCH.with_borrow_mut(std::mem::take);
    let frame = (|| {
        let bytes = &mut scratch.file;
        bytes.clear();
        let mut file = File::open(path).map_err(|e| Error::io(path, e))?;
        let size = file.metadata().map(|m| m.len()).unwrap_or(0);
        let size = usize::try_from(size)
            .unwrap_or(usize::MAX)
            .saturating_add(1);
        // A failed allocation is an error, not an abort (as in `fs::read`).
        bytes.try_reserve(size).map_err(|_| {
            let e = std::io::Error::new(std::io::ErrorKind::OutOfMemory, "too large to read");
            Error::io(path, e)
        })?;
        file.read_to_end(bytes).map_err(|e| Error::io(path, e))?;
        decode_bytes(path, &scratch.file, &mut scratch.png, reuse, single_page)
    })();
    if scratch.file.capacity() > MAX_KEPT_SCRATCH {
        scratch.file = Vec::new();
    }
    scratch.png.trim(MAX_KEPT_SCRATCH);
    SCRATCH.with_borrow_mut(|s| *s = scratch);
    frame
}

/// Decodes a file's bytes; `single_page` rejects a TIFF with more pages.
pub(super) fn decode_bytes(
    path: &Path,
    bytes: &[u8],
    png: &mut png_fast::Scratch,
    reuse: Vec<u8>,
    single_page: bool,
) -> Result<Frame> {
    if is_tiff(bytes) {
        let mut dec = TiffDecoder::new(Cursor::new(bytes)).map_err(|e| tiff_error(path, e))?;
        let frame = tiff_page(path, &mut dec)?;
        if single_page && dec.more_images() {
            return Err(Error::Unsupported {
                path: path.to_path_buf(),
                message: "a multi-page TIFF must be the only input of a stack".into(),
            });
        }
        return Ok(frame);
    }
    if let Some(frame) = png_fast::decode_with(bytes, png, reuse) {
        return Ok(frame);
    }
    let reader = image::ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| Error::io(path, e))?;
    if reader.format().is_none() {
        return Err(Error::Decode {
            path: path.to_path_buf(),
            message: "not a PNG, JPEG or TIFF image (unknown file signature)".into(),
        });
    }
    let image = reader.decode().map_err(|e| image_error(path, e))?;
    from_dynamic(path, image)
}

pub(super) fn image_error(path: &Path, e: image::ImageError) -> Error {
    use image::ImageError as E;
    let path = path.to_path_buf();
    match e {
        // Decoding reads from memory: an I/O error here means bad data.
        E::IoError(source) => Error::Decode {
            path,
            message: format!("truncated or corrupt image ({source})"),
        },
        E::Unsupported(_) | E::Limits(_) => Error::Unsupported {
            path,
            message: e.to_string(),
        },
        _ => Error::Decode {
            path,
            message: e.to_string(),
        },
    }
}

pub(super) fn tiff_error(path: &Path, e: TiffError) -> Error {
    let path = path.to_path_buf();
    match e {
        TiffError::IoError(source) if source.kind() == std::io::ErrorKind::UnexpectedEof => {
            Error::Decode {
                path,
                message: "truncated TIFF (unexpected end of file)".into(),
            }
        }
        TiffError::IoError(source) => Error::Io { path, source },
        TiffError::UnsupportedError(_) | TiffError::LimitsExceeded | TiffError::IntSizeError => {
            Error::Unsupported {
                path,
                message: e.to_string(),
            }
        }
        _ => Error::Decode {
            path,
            message: e.to_string(),
        },
    }
}

/// 16-bit luma with the weights of [`crate::frame::luma`].
pub(super) fn luma16(r: u16, g: u16, b: u16) -> u16 {
    ((77 * r as u32 + 150 * g as u32 + 29 * b as u32 + 128) >> 8) as u16
}

pub(super) fn drop_alpha<T: Copy>(data: &[T], channels: usize, keep: usize) -> Vec<T> {
    data.chunks_exact(channels)
        .flat_map(|px| px[..keep].iter().copied())
        .collect()
}

pub(super) fn rgb16_to_gray(data: &[u16], channels: usize) -> Vec<u16> {
    data.chunks_exact(channels)
        .map(|px| luma16(px[0], px[1], px[2]))
        .collect()
}

pub(super) fn from_dynamic(path: &Path, image: image::DynamicImage) -> Result<Frame> {
    use image::DynamicImage as D;
    let (w, h) = (image.width(), image.height());
    match image {
        D::ImageLuma8(b) => Frame::gray8(w, h, b.into_raw()),
        D::ImageLumaA8(b) => Frame::gray8(w, h, drop_alpha(b.as_raw(), 2, 1)),
        D::ImageLuma16(b) => Frame::gray16(w, h, b.into_raw()),
        D::ImageLumaA16(b) => Frame::gray16(w, h, drop_alpha(b.as_raw(), 2, 1)),
        D::ImageRgb8(b) => Frame::rgb8(w, h, b.into_raw()),
        D::ImageRgba8(b) => Frame::rgb8(w, h, drop_alpha(b.as_raw(), 4, 3)),
        D::ImageRgb16(b) => Frame::gray16(w, h, rgb16_to_gray(b.as_raw(), 3)),
        D::ImageRgba16(b) => Frame::gray16(w, h, rgb16_to_gray(b.as_raw(), 4)),
        other => Err(Error::Unsupported {
            path: path.to_path_buf(),
            message: format!(
                "{:?} pixels are not supported (8/16-bit grey or RGB)",
                other.color()
            ),
        }),
    }
}

/// Decodes the page the decoder stands on.
pub(super) fn tiff_page<R: Read + Seek>(path: &Path, dec: &mut TiffDecoder<R>) -> Result<Frame> {
    let err = |e| tiff_error(path, e);
    let (w, h) = dec.dimensions().map_err(err)?;
    let color = dec.colortype().map_err(err)?;
    let unsupported = || {
        Error::Unsupported {
        path: path.to_path_buf(),
        message: format!(
            "TIFF pages of type {color:?} are not supported (8/16-bit grey, 8-bit RGB, 16-bit RGB as grey)"
        ),
    }
    };
    if !matches!(
        color,
        TiffColor::Gray(8 | 16)
            | TiffColor::GrayA(8 | 16)
            | TiffColor::RGB(8 | 16)
            | TiffColor::RGBA(8 | 16)
    ) {
        return Err(unsupported());
    }
    if w == 0 || h == 0 {
        return Err(Error::ZeroSize {
            width: w,
            height: h,
        });
    }
    match (color, dec.read_image().map_err(err)?) {
        (TiffColor::Gray(8), DecodingResult::U8(v)) => Frame::gray8(w, h, v),
        (TiffColor::GrayA(8), DecodingResult::U8(v)) => Frame::gray8(w, h, drop_alpha(&v, 2, 1)),
        (TiffColor::Gray(16), DecodingResult::U16(v)) => Frame::gray16(w, h, v),
        (TiffColor::GrayA(16), DecodingResult::U16(v)) => Frame::gray16(w, h, drop_alpha(&v, 2, 1)),
        (TiffColor::RGB(8), DecodingResult::U8(v)) => Frame::rgb8(w, h, v),
        (TiffColor::RGBA(8), DecodingResult::U8(v)) => Frame::rgb8(w, h, drop_alpha(&v, 4, 3)),
        (TiffColor::RGB(16), DecodingResult::U16(v)) => Frame::gray16(w, h, rgb16_to_gray(&v, 3)),
        (TiffColor::RGBA(16), DecodingResult::U16(v)) => Frame::gray16(w, h, rgb16_to_gray(&v, 4)),
        // Same bit depth but signed or float samples.
        _ => Err(unsupported()),
    }
}

pub(super) fn open_tiff(path: &Path) -> Result<TiffDecoder<BufReader<File>>> {
    let file = File::open(path).map_err(|e| Error::io(path, e))?;
    TiffDecoder::new(BufReader::new(file)).map_err(|e| tiff_error(path, e))
}

/// The number of pages (images) of a TIFF file.
pub fn tiff_page_count(path: impl AsRef<Path>) -> Result<usize> {
    let path = path.as_ref();
    let mut dec = open_tiff(path)?;
    let mut pages = 1;
    while dec.more_images() {
        dec.next_image().map_err(|e| tiff_error(path, e))?;
        pages += 1;
    }
    Ok(pages)
}

/// Reads a 32-bit float grey TIFF (as written by [`super::write_tiff_f32`]):
/// `(width, height, samples)`.
pub fn read_tiff_f32(path: impl AsRef<Path>) -> Result<(u32, u32, Vec<f32>)> {
    let path = path.as_ref();
    let mut dec = open_tiff(path)?;
    let err = |e| tiff_error(path, e);
    let (w, h) = dec.dimensions().map_err(err)?;
    match dec.read_image().map_err(err)? {
        DecodingResult::F32(v) if v.len() == w as usize * h as usize => Ok((w, h, v)),
        _ => Err(Error::Unsupported {
            path: path.to_path_buf(),
            message: "not a 32-bit float grey TIFF".into(),
        }),
    }
}
