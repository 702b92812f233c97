//! Loading frames and writing results.
//!
//! **Inputs.** A focal stack comes from a list of image files (plane order =
//! list order), from a directory, or from one multi-page TIFF:
//! - a directory contributes its files whose extension is one of
//!   [`IMAGE_EXTENSIONS`] (`png`, `jpg`, `jpeg`, `tif`, `tiff`, any case; these
//!   are the formats this build decodes) that form its numbered series
//!   ([`discover`]: `img1 … img30`, ordered by number; strays such as a
//!   reference image are skipped and reported); hidden files (`.name`) and
//!   sub-directories are skipped, and a directory without images is an error;
//! - a single TIFF input with several pages is a stack, one page per plane.
//!   A multi-page TIFF among other inputs is an error rather than silently
//!   reading only its first page.
//!
//! Files are recognised by their content (signature), not their extension.
//! TIFF goes through the `tiff` crate (every page, 8/16-bit grey, 8-bit RGB),
//! PNG and JPEG through `image`; 8/16-bit grey and RGB PNGs first through a
//! faster decoder of their own (`png_fast`), which leaves every other or
//! malformed file to `image`.
//!
//! **Conversions** into [`Frame`]: grey 8/16 → `Gray8`/`Gray16`, RGB 8 →
//! `Rgb8`; alpha is dropped (RGBA → RGB, grey+alpha → grey). 16-bit RGB becomes
//! `Gray16` through the luma weights of [`crate::frame::luma`] (the stacker has
//! no 16-bit colour format; keeping the depth matters more to a focus measure
//! than the colour). Palette TIFF, CMYK, float and signed samples are
//! [`Error::Unsupported`].
//!
//! **Streaming.** [`FrameSource`] lists its inputs up front and decodes them
//! ahead of the caller on the rayon pool, a bounded window of frames at a
//! time, so memory does not grow with the number of planes.
//!
//! **Writing** is atomic: every writer writes `NAME.tmp` and renames it to
//! `NAME` only when the whole file was written, so a failure never leaves a
//! half-written file. [`stage`] and [`Staged`] split the two steps so that a
//! caller can write several files and rename them together.

use std::cmp::Ordering;
use std::collections::VecDeque;
use std::ffi::OsString;
use std::fs::{self, File};
use std::io::{BufReader, BufWriter, Cursor, Read, Seek, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{self, AtomicBool};
use std::sync::{Arc, Mutex};

use crossbeam_channel::{Receiver, Sender};
use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use image::{ExtendedColorType, ImageEncoder};
use tiff::decoder::{Decoder as TiffDecoder, DecodingResult};
use tiff::encoder::{colortype, TiffEncoder};
use tiff::{ColorType as TiffColor, TiffError};

use crate::error::{Error, Result};
use crate::frame::{Frame, FrameView, PixelSlice, Pixels};

mod discover;
mod png_fast;

pub use discover::{discover, DiscoverOptions, Discovery};

/// File extensions (lower case) a directory listing takes as images.
pub const IMAGE_EXTENSIONS: &[&str] = &["png", "jpg", "jpeg", "tif", "tiff"];

/// Whether `path` has one of the [`IMAGE_EXTENSIONS`] (case-insensitive).
pub fn is_image_path(path: &Path) -> bool {
    path.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| IMAGE_EXTENSIONS.iter().any(|x| x.eq_ignore_ascii_case(e)))
}

/// Natural order of file names (`natord`, case-insensitive): digit runs
/// compare as numbers (`f2 < f10`; zero-padded runs such as `f007` compare
/// left-aligned, as in `strnatcmp`). Names equal that way fall back to byte
/// order.
pub fn natural_cmp(a: &str, b: &str) -> Ordering {
    natord::compare_ignore_case(a, b).then_with(|| a.cmp(b))
}

/// Every image file of `dir`, in natural order of names (what [`discover`]
/// takes with [`DiscoverOptions::all_files`]).
/// A directory without any is an [`Error::Decode`] naming it.
pub fn list_images(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut files: Vec<(String, PathBuf)> = Vec::new();
    for entry in fs::read_dir(dir).map_err(|e| Error::io(dir, e))? {
        let entry = entry.map_err(|e| Error::io(dir, e))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        let path = entry.path();
        if name.starts_with('.') || !is_image_path(&path) || !path.is_file() {
            continue;
        }
        files.push((name, path));
    }
    if files.is_empty() {
        return Err(Error::Decode {
            path: dir.to_path_buf(),
            message: format!(
                "the directory holds no image files ({})",
                IMAGE_EXTENSIONS.join(", ")
            ),
        });
    }
    files.sort_by(|a, b| natural_cmp(&a.0, &b.0));
    Ok(files.into_iter().map(|(_, p)| p).collect())
}

fn is_tiff(head: &[u8]) -> bool {
    // Classic TIFF (42) and BigTIFF (43), both byte orders.
    matches!(
        head.get(..4),
        Some(b"II*\0") | Some(b"MM\0*") | Some(b"II+\0") | Some(b"MM\0+")
    )
}

fn file_is_tiff(path: &Path) -> Result<bool> {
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
struct Scratch {
    file: Vec<u8>,
    png: png_fast::Scratch,
}

/// A thread keeps no buffer larger than this between files (a 2048² RGB
/// frame's rows are 12 MiB).
const MAX_KEPT_SCRATCH: usize = 16 << 20;

thread_local! {
    static SCRATCH: std::cell::RefCell<Scratch> = std::cell::RefCell::default();
}

/// Reads and decodes `path` with this thread's [`Scratch`]; `reuse` may
/// become the frame's pixels (see [`png_fast::decode_with`]).
fn read_frame(path: &Path, reuse: Vec<u8>, single_page: bool) -> Result<Frame> {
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
fn decode_bytes(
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

fn image_error(path: &Path, e: image::ImageError) -> Error {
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

fn tiff_error(path: &Path, e: TiffError) -> Error {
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
fn luma16(r: u16, g: u16, b: u16) -> u16 {
    ((77 * r as u32 + 150 * g as u32 + 29 * b as u32 + 128) >> 8) as u16
}

fn drop_alpha<T: Copy>(data: &[T], channels: usize, keep: usize) -> Vec<T> {
    data.chunks_exact(channels)
        .flat_map(|px| px[..keep].iter().copied())
        .collect()
}

fn rgb16_to_gray(data: &[u16], channels: usize) -> Vec<u16> {
    data.chunks_exact(channels)
        .map(|px| luma16(px[0], px[1], px[2]))
        .collect()
}

fn from_dynamic(path: &Path, image: image::DynamicImage) -> Result<Frame> {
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
fn tiff_page<R: Read + Seek>(path: &Path, dec: &mut TiffDecoder<R>) -> Result<Frame> {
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

fn open_tiff(path: &Path) -> Result<TiffDecoder<BufReader<File>>> {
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

enum Kind {
    /// One frame per input file, decoded ahead on the rayon pool.
    Files,
    /// The pages of the one input TIFF, read in order by one decoder (stacks
    /// are mostly uncompressed, so this is bound by the disk, not the CPU).
    Pages(Option<Box<TiffDecoder<BufReader<File>>>>),
}

/// The frames of a focal stack, listed up front and decoded ahead of the
/// caller: files on the rayon pool, at most a window of frames in flight
/// (default: four per rayon thread, at least 8), so memory stays bounded whatever the
/// number of planes, and decoding overlaps whatever the caller does with the
/// frames. An iterator of `Result<Frame>` in input order; it ends after the
/// first error.
pub struct FrameSource {
    kind: Kind,
    inputs: Vec<PathBuf>,
    len: usize,
    /// The next frame to hand out, and the next to start decoding.
    next: usize,
    issued: usize,
    window: usize,
    /// Frames `next..issued`: decoded (`Some`) or still in flight.
    ready: VecDeque<Option<Result<Frame>>>,
    decoded_tx: Sender<(usize, Result<Frame>)>,
    decoded_rx: Receiver<(usize, Result<Frame>)>,
    /// Set after an error and on drop: decodes not started yet are skipped.
    cancelled: Arc<AtomicBool>,
    failed: bool,
    /// Pixel buffers of frames handed back ([`FrameSource::recycle`]).
    spare: Arc<Mutex<Vec<Vec<u8>>>>,
    /// What each folder input held ([`FrameSource::discoveries`]).
    discoveries: Vec<Discovery>,
}

impl FrameSource {
    /// Lists the frames of `inputs`: image files, directories (their images in
    /// natural order) or one multi-page TIFF, see the module doc. Missing
    /// paths and empty directories fail here; decoding errors come from the
    /// iterator.
    pub fn open<P: AsRef<Path>>(inputs: &[P]) -> Result<Self> {
        Self::open_with(inputs, &DiscoverOptions::default())
    }

    /// [`FrameSource::open`], with a folder's planes chosen by `discovery`
    /// ([`discover`]: its numbered series, strays skipped). What was found
    /// in each folder is kept for the caller's warnings
    /// ([`FrameSource::discoveries`]).
    pub fn open_with<P: AsRef<Path>>(inputs: &[P], discovery: &DiscoverOptions) -> Result<Self> {
        let mut files = Vec::new();
        let mut found = Vec::new();
        for input in inputs {
            let input = input.as_ref();
            let meta = fs::metadata(input).map_err(|e| Error::io(input, e))?;
            if meta.is_dir() {
                let d = discover(input, discovery)?;
                files.extend(d.files.iter().cloned());
                found.push(d);
            } else {
                files.push(input.to_path_buf());
            }
        }
        if files.is_empty() {
            return Err(Error::EmptyStack);
        }
        if files.len() == 1 && file_is_tiff(&files[0])? {
            let pages = tiff_page_count(&files[0])?;
            if pages > 1 {
                return Ok(Self::with_kind(Kind::Pages(None), files, pages, found));
            }
        }
        let len = files.len();
        Ok(Self::with_kind(Kind::Files, files, len, found))
    }

    fn with_kind(kind: Kind, inputs: Vec<PathBuf>, len: usize, found: Vec<Discovery>) -> Self {
        let (decoded_tx, decoded_rx) = crossbeam_channel::unbounded();
        FrameSource {
            kind,
            inputs,
            len,
            next: 0,
            issued: 0,
            window: (4 * rayon::current_num_threads()).max(8),
            ready: VecDeque::new(),
            decoded_tx,
            decoded_rx,
            cancelled: Arc::new(AtomicBool::new(false)),
            failed: false,
            spare: Arc::default(),
            discoveries: found,
        }
    }

    /// What [`discover`] found in each folder input, in input order (empty
    /// when only files were given).
    pub fn discoveries(&self) -> &[Discovery] {
        &self.discoveries
    }

    /// Sets how many frames are decoded ahead at most (at least 1).
    pub fn with_window(mut self, frames: usize) -> Self {
        self.window = frames.max(1);
        self
    }

    /// The number of frames (planes).
    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The input files: one per frame, or the one multi-page TIFF.
    pub fn inputs(&self) -> &[PathBuf] {
        &self.inputs
    }

    /// Whether the frames are the pages of one multi-page TIFF.
    pub fn is_multipage(&self) -> bool {
        matches!(self.kind, Kind::Pages(_))
    }

    /// A human-readable name of frame `i`: its file, or `FILE page K` (from 1).
    pub fn label(&self, i: usize) -> String {
        match &self.kind {
            Kind::Files => self
                .inputs
                .get(i)
                .map(|p| p.display().to_string())
                .unwrap_or_default(),
            Kind::Pages(_) => format!("{} page {}", self.inputs[0].display(), i + 1),
        }
    }

    /// Hands back a frame the caller is done with: the next frames decode
    /// into its pixel buffer (8-bit frames), rather than into fresh pages.
    pub fn recycle(&self, frame: Frame) {
        if let Pixels::Gray8(v) | Pixels::Rgb8(v) = frame.into_pixels() {
            let mut spare = crate::pool::lock(&self.spare);
            if spare.len() < self.window {
                spare.push(v);
            }
        }
    }

    /// Starts decoding files until `window` frames are in flight or ready.
    fn issue(&mut self) {
        while self.issued < self.len && self.issued < self.next + self.window {
            let (i, path) = (self.issued, self.inputs[self.issued].clone());
            let (tx, cancelled) = (self.decoded_tx.clone(), Arc::clone(&self.cancelled));
            let spare = Arc::clone(&self.spare);
            // FIFO: from a pool thread too, the frames decode in order.
            rayon::spawn_fifo(move || {
                if cancelled.load(atomic::Ordering::Relaxed) {
                    return; // after an error, or the source is gone
                }
                let reuse = crate::pool::lock(&spare).pop().unwrap_or_default();
                let frame = std::panic::catch_unwind(|| read_frame(&path, reuse, true))
                    .unwrap_or_else(|_| {
                        Err(Error::Decode {
                            path: path.clone(),
                            message: "the decoder failed (panicked) on this file".into(),
                        })
                    });
                // The source may have been dropped: nobody wants the frame.
                let _ = tx.send((i, frame));
            });
            self.ready.push_back(None);
            self.issued += 1;
        }
    }

    /// Frame `next`, once its decode has finished. On a rayon thread it runs
    /// other jobs (the decodes among them) while it waits, rather than block.
    fn take_decoded(&mut self) -> Result<Frame> {
        while self.ready[0].is_none() {
            // The sender lives in `self`: the channel cannot disconnect.
            let (i, frame) = crate::pool::recv_helping_pool(&self.decoded_rx)
                .expect("FrameSource holds a sender");
            self.ready[i - self.next] = Some(frame);
        }
        self.ready.pop_front().flatten().expect("checked above")
    }

    fn next_page(&mut self) -> Result<Frame> {
        let Kind::Pages(decoder) = &mut self.kind else {
            unreachable!("only a multi-page TIFF has pages")
        };
        let path = &self.inputs[0];
        let dec = match decoder {
            Some(dec) => {
                dec.next_image().map_err(|e| tiff_error(path, e))?;
                dec
            }
            None => decoder.insert(Box::new(open_tiff(path)?)),
        };
        tiff_page(path, dec)
    }
}

impl Drop for FrameSource {
    fn drop(&mut self) {
        self.cancelled.store(true, atomic::Ordering::Relaxed);
    }
}

impl Iterator for FrameSource {
    type Item = Result<Frame>;

    fn next(&mut self) -> Option<Result<Frame>> {
        if self.failed || self.next >= self.len {
            return None;
        }
        let item = match self.kind {
            Kind::Files => {
                self.issue();
                let frame = self.take_decoded();
                self.next += 1;
                self.issue();
                frame
            }
            Kind::Pages(_) => {
                self.next += 1;
                self.next_page()
            }
        };
        if item.is_err() {
            self.failed = true;
            self.ready.clear();
            self.cancelled.store(true, atomic::Ordering::Relaxed);
        }
        Some(item)
    }

    fn size_hint(&self) -> (usize, Option<usize>) {
        if self.failed {
            return (0, Some(0));
        }
        (0, Some(self.len - self.next))
    }
}

/// Loads every frame of `inputs` (see [`FrameSource::open`]) into memory.
pub fn load_frames<P: AsRef<Path>>(inputs: &[P]) -> Result<Vec<Frame>> {
    FrameSource::open(inputs)?.collect()
}

/// Reads a 32-bit float grey TIFF (as written by [`write_tiff_f32`]):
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

// ---------------------------------------------------------------- writing

/// A file written under `NAME.tmp`, waiting to be renamed to `NAME` by
/// [`Staged::commit`] (or [`commit_staged`]). Dropped without a commit, it
/// removes its temp file.
#[derive(Debug)]
pub struct Staged {
    tmp: PathBuf,
    dest: PathBuf,
    /// The written file until it is synced.
    unsynced: Option<File>,
    committed: bool,
}

impl Staged {
    /// The final path.
    pub fn path(&self) -> &Path {
        &self.dest
    }

    /// Waits until the file's content is on the disk (once).
    pub fn sync(&mut self) -> Result<()> {
        if let Some(file) = self.unsynced.take() {
            file.sync_all().map_err(|e| Error::io(&self.tmp, e))?;
        }
        Ok(())
    }

    /// Syncs the temp file and renames it into place.
    pub fn commit(mut self) -> Result<PathBuf> {
        self.sync()?;
        fs::rename(&self.tmp, &self.dest).map_err(|e| Error::io(&self.dest, e))?;
        self.committed = true;
        Ok(self.dest.clone())
    }
}

/// Commits every staged file: syncs each (unless `sync` is false), then
/// renames them all into place. If a sync or a rename fails, the files
/// already renamed are removed and the rest are dropped (their temps removed).
///
/// Without the sync a renamed file is still whole for any reader, and after
/// the process is killed, but an operating-system crash soon after may leave
/// it empty: what most tools that write files accept. With it, each file
/// costs a journal commit (0.3–1 ms here, one after the other however they
/// are issued).
pub fn commit_staged(mut staged: Vec<Staged>, sync: bool) -> Result<Vec<PathBuf>> {
    if sync {
        staged.iter_mut().try_for_each(Staged::sync)?;
    } else {
        staged.iter_mut().for_each(|s| s.unsynced = None);
    }
    let mut done = Vec::with_capacity(staged.len());
    for s in staged {
        match s.commit() {
            Ok(p) => done.push(p),
            Err(e) => {
                for p in &done {
                    let _ = fs::remove_file(p);
                }
                return Err(e);
            }
        }
    }
    Ok(done)
}

impl Drop for Staged {
    fn drop(&mut self) {
        if !self.committed {
            let _ = fs::remove_file(&self.tmp);
        }
    }
}

/// `path` with `.tmp` appended to its file name.
pub fn tmp_path(path: &Path) -> PathBuf {
    let mut name: OsString = path.file_name().map(Into::into).unwrap_or_default();
    name.push(".tmp");
    path.with_file_name(name)
}

/// Writes `NAME.tmp` with `write`; on any error the temp file is removed.
/// Commit the result to sync it and rename it to `NAME`.
pub fn stage(
    path: impl AsRef<Path>,
    write: impl FnOnce(&mut BufWriter<File>) -> Result<()>,
) -> Result<Staged> {
    let dest = path.as_ref().to_path_buf();
    let tmp = tmp_path(&dest);
    let file = File::create(&tmp).map_err(|e| Error::io(&tmp, e))?;
    let mut staged = Staged {
        tmp,
        dest,
        unsynced: None,
        committed: false,
    };
    let mut out = BufWriter::new(file);
    write(&mut out)?;
    let file = out
        .into_inner()
        .map_err(|e| Error::io(&staged.tmp, e.into_error()))?;
    staged.unsynced = Some(file);
    Ok(staged)
}

/// Stages `bytes` as the content of `path` (see [`stage`]).
pub fn stage_bytes(path: impl AsRef<Path>, bytes: &[u8]) -> Result<Staged> {
    let path = path.as_ref();
    stage(path, |w| {
        w.write_all(bytes).map_err(|source| Error::io(path, source))
    })
}

/// Writes `path` atomically (`NAME.tmp`, then a rename).
pub fn write_atomic(
    path: impl AsRef<Path>,
    write: impl FnOnce(&mut BufWriter<File>) -> Result<()>,
) -> Result<()> {
    stage(path, write)?.commit().map(|_| ())
}

fn encode_error(path: &Path, e: image::ImageError) -> Error {
    match e {
        image::ImageError::IoError(source) => Error::io(path, source),
        other => Error::Unsupported {
            path: path.to_path_buf(),
            message: other.to_string(),
        },
    }
}

fn tiff_write_error(path: &Path, e: TiffError) -> Error {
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

fn tiff_page_write<W: Write + Seek>(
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

fn write_pages_staged<'a>(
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

// ---------------------------------------------------------------- colour

/// The Turbo colormap (Mikhailov, Google 2019) at `t` ∈ [0, 1] (clamped).
///
/// Turbo is a perceptually smooth rainbow that keeps depth ordering readable
/// at a glance. This is its published degree-5 polynomial approximation
/// (Copyright 2019 Google LLC, Apache-2.0; authors Anton Mikhailov and Ruofei
/// Du), used instead of the 256-entry table to keep the code short; it stays
/// within a few 1/255 of the table.
pub fn turbo(t: f32) -> [u8; 3] {
    const R: [f64; 6] = [
        0.135_721_38,
        4.615_392_60,
        -42.660_322_58,
        132.131_082_34,
        -152.942_393_96,
        59.286_379_43,
    ];
    const G: [f64; 6] = [
        0.091_402_61,
        2.194_188_39,
        4.842_966_58,
        -14.185_033_33,
        4.277_298_57,
        2.829_566_04,
    ];
    const B: [f64; 6] = [
        0.106_673_30,
        12.641_946_08,
        -60.582_048_36,
        110.362_767_71,
        -89.903_109_12,
        27.348_249_73,
    ];
    let t = if t.is_nan() {
        0.0
    } else {
        t.clamp(0.0, 1.0) as f64
    };
    let poly = |c: &[f64; 6]| c.iter().rev().fold(0.0, |acc, &k| acc * t + k);
    let byte = |v: f64| (v.clamp(0.0, 1.0) * 255.0).round() as u8;
    [byte(poly(&R)), byte(poly(&G)), byte(poly(&B))]
}

/// A colour picture of a depth map: [`turbo`] over `range_um` (low = blue,
/// high = red), dimmed where the confidence is low. The brightness is
/// `0.15 + 0.85·min(1, c / c99)` with `c99` the 99th percentile of the
/// confidence, so the best-textured pixels are fully bright whatever the
/// confidence scale. Non-finite depths are black.
pub fn colorize_depth(
    width: u32,
    height: u32,
    depth_um: &[f32],
    confidence: Option<&[f32]>,
    range_um: (f32, f32),
) -> Result<Frame> {
    let n = width as usize * height as usize;
    if depth_um.len() != n {
        return Err(Error::BufferLength {
            want: n,
            got: depth_um.len(),
        });
    }
    if let Some(c) = confidence {
        if c.len() != n {
            return Err(Error::BufferLength {
                want: n,
                got: c.len(),
            });
        }
    }
    let (lo, hi) = range_um;
    let span = hi - lo;
    let c99 = confidence.map(|c| percentile(c, 0.99)).unwrap_or(1.0);
    let mut rgb = Vec::with_capacity(3 * n);
    for i in 0..n {
        let d = depth_um[i];
        if !d.is_finite() {
            rgb.extend_from_slice(&[0, 0, 0]);
            continue;
        }
        let t = if span > 0.0 { (d - lo) / span } else { 0.5 };
        let gain = match confidence {
            Some(c) if c99 > 0.0 => 0.15 + 0.85 * (c[i] / c99).clamp(0.0, 1.0),
            _ => 1.0,
        };
        let px = turbo(t);
        rgb.extend(px.iter().map(|&v| (v as f32 * gain).round() as u8));
    }
    Frame::rgb8(width, height, rgb)
}

/// The `q`-quantile of the finite values (0 when there are none).
fn percentile(values: &[f32], q: f32) -> f32 {
    let mut v: Vec<f32> = values.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return 0.0;
    }
    let k = ((v.len() - 1) as f32 * q).round() as usize;
    let (_, x, _) = v.select_nth_unstable_by(k, |a, b| a.total_cmp(b));
    *x
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::PixelFormat;

    fn pattern8(w: u32, h: u32, seed: u32) -> Frame {
        let data = (0..w * h)
            .map(|i| (i.wrapping_mul(2654435761).wrapping_add(seed * 97) >> 13) as u8)
            .collect();
        Frame::gray8(w, h, data).unwrap()
    }

    fn pattern16(w: u32, h: u32, seed: u32) -> Frame {
        let data = (0..w * h)
            .map(|i| (i.wrapping_mul(2654435761).wrapping_add(seed * 7919) >> 7) as u16)
            .collect();
        Frame::gray16(w, h, data).unwrap()
    }

    fn pattern_rgb(w: u32, h: u32, seed: u32) -> Frame {
        let data = (0..3 * w * h)
            .map(|i| (i.wrapping_mul(40503).wrapping_add(seed * 31) >> 3) as u8)
            .collect();
        Frame::rgb8(w, h, data).unwrap()
    }

    fn names(paths: &[PathBuf]) -> Vec<String> {
        paths
            .iter()
            .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
            .collect()
    }

    #[test]
    fn natural_order() {
        let mut v = vec![
            "img_10.tif",
            "f10.png",
            "f2.png",
            "img_9.tif",
            "f1.png",
            "F3.png",
        ];
        v.sort_by(|a, b| natural_cmp(a, b));
        assert_eq!(
            v,
            [
                "f1.png",
                "f2.png",
                "F3.png",
                "f10.png",
                "img_9.tif",
                "img_10.tif"
            ]
        );
    }

    #[test]
    fn directory_listing_filters_and_sorts() {
        let dir = tempfile::tempdir().unwrap();
        for name in [
            "img10.png",
            "img2.PNG",
            "img1.jpg",
            ".hidden.png",
            "notes.txt",
        ] {
            fs::write(dir.path().join(name), b"x").unwrap();
        }
        fs::create_dir(dir.path().join("img3.png")).unwrap();
        let files = list_images(dir.path()).unwrap();
        assert_eq!(names(&files), ["img1.jpg", "img2.PNG", "img10.png"]);
    }

    #[test]
    fn empty_directory_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        fs::write(dir.path().join("readme.txt"), b"x").unwrap();
        let err = FrameSource::open(&[dir.path()]).err().unwrap();
        assert!(matches!(err, Error::Decode { .. }), "{err}");
        assert!(err.to_string().contains("no image files"));
    }

    #[test]
    fn missing_path_is_io_error() {
        let err = FrameSource::open(&["/nonexistent/allfocus/x.png"])
            .err()
            .unwrap();
        assert!(matches!(err, Error::Io { .. }), "{err}");
    }

    #[test]
    fn png_round_trip_all_formats() {
        let dir = tempfile::tempdir().unwrap();
        for (i, f) in [pattern8(7, 5, 1), pattern16(7, 5, 2), pattern_rgb(7, 5, 3)]
            .iter()
            .enumerate()
        {
            let p = dir.path().join(format!("{i}.png"));
            write_png(&p, f).unwrap();
            assert_eq!(&read_image(&p).unwrap(), f);
        }
    }

    #[test]
    fn alpha_is_dropped_and_rgb16_becomes_grey() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("rgba.png");
        image::RgbaImage::from_raw(2, 1, vec![1, 2, 3, 255, 4, 5, 6, 0])
            .unwrap()
            .save(&p)
            .unwrap();
        assert_eq!(
            read_image(&p).unwrap(),
            Frame::rgb8(2, 1, vec![1, 2, 3, 4, 5, 6]).unwrap()
        );
        let p = dir.path().join("la.png");
        image::GrayAlphaImage::from_raw(2, 1, vec![9, 1, 8, 2])
            .unwrap()
            .save(&p)
            .unwrap();
        assert_eq!(
            read_image(&p).unwrap(),
            Frame::gray8(2, 1, vec![9, 8]).unwrap()
        );
        let p = dir.path().join("rgb16.png");
        image::ImageBuffer::<image::Rgb<u16>, _>::from_raw(1, 1, vec![1000u16, 2000, 3000])
            .unwrap()
            .save(&p)
            .unwrap();
        assert_eq!(
            read_image(&p).unwrap(),
            Frame::gray16(1, 1, vec![luma16(1000, 2000, 3000)]).unwrap()
        );
    }

    #[test]
    fn jpeg_reads_as_rgb() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("photo.JPG");
        image::RgbImage::from_fn(16, 8, |x, y| image::Rgb([x as u8 * 9, y as u8 * 20, 90]))
            .save_with_format(&p, image::ImageFormat::Jpeg)
            .unwrap();
        let f = read_image(&p).unwrap();
        assert_eq!(
            (f.width(), f.height(), f.format()),
            (16, 8, PixelFormat::Rgb8)
        );
    }

    fn multipage_round_trip(frames: &[Frame]) {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("stack.tif");
        write_multipage_tiff(&p, frames.iter().map(|f| f.view())).unwrap();
        assert_eq!(tiff_page_count(&p).unwrap(), frames.len());
        let source = FrameSource::open(&[&p]).unwrap();
        assert!(source.is_multipage());
        assert_eq!(source.len(), frames.len());
        assert_eq!(source.inputs(), std::slice::from_ref(&p));
        let back: Vec<Frame> = source.collect::<Result<_>>().unwrap();
        assert_eq!(back, frames);
        // The image crate route (first page only) agrees on page one.
        assert_eq!(read_image(&p).unwrap(), frames[0]);
    }

    #[test]
    fn multipage_tiff_round_trip_8_bit() {
        let frames: Vec<Frame> = (0..5).map(|k| pattern8(9, 4, k)).collect();
        multipage_round_trip(&frames);
    }

    #[test]
    fn multipage_tiff_round_trip_16_bit() {
        let frames: Vec<Frame> = (0..4).map(|k| pattern16(6, 7, k)).collect();
        multipage_round_trip(&frames);
    }

    #[test]
    fn multipage_tiff_round_trip_rgb() {
        let frames: Vec<Frame> = (0..3).map(|k| pattern_rgb(5, 3, k)).collect();
        multipage_round_trip(&frames);
    }

    #[test]
    fn multipage_tiff_among_other_inputs_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let a = dir.path().join("a.png");
        let b = dir.path().join("b.tif");
        write_png(&a, &pattern8(4, 4, 0)).unwrap();
        write_multipage_tiff(&b, [pattern8(4, 4, 1).view(), pattern8(4, 4, 2).view()]).unwrap();
        let frames: Vec<Result<Frame>> = FrameSource::open(&[&a, &b]).unwrap().collect();
        assert_eq!(frames.len(), 2);
        assert!(matches!(frames[1], Err(Error::Unsupported { .. })));
    }

    #[test]
    fn source_decodes_in_bounded_windows_and_stops_after_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let mut paths = Vec::new();
        for k in 0..7 {
            let p = dir.path().join(format!("f{k}.png"));
            write_png(&p, &pattern8(5, 5, k)).unwrap();
            paths.push(p);
        }
        fs::write(&paths[5], b"\x89PNG\r\n\x1a\ngarbage").unwrap();
        let mut source = FrameSource::open(&paths).unwrap().with_window(3);
        for k in 0..5 {
            assert_eq!(source.next().unwrap().unwrap(), pattern8(5, 5, k));
            // Decoded or in flight: never more than the window.
            assert!(source.ready.len() <= 3);
            assert_eq!(source.issued - source.next, source.ready.len());
        }
        let err = source.next().unwrap().err().unwrap();
        assert!(matches!(err, Error::Decode { .. }), "{err}");
        assert!(source.next().is_none());
    }

    #[test]
    fn recycled_buffers_and_kept_scratch_give_the_same_frames() {
        // Sizes and formats that change from frame to frame, so that every
        // reused buffer (the file's bytes, the inflated rows, a recycled
        // frame) is at times longer and at times shorter than needed.
        let dir = tempfile::tempdir().unwrap();
        let frames = [
            pattern8(64, 48, 1),
            pattern_rgb(9, 7, 2),
            pattern16(33, 5, 3),
            pattern8(3, 2, 4),
            pattern_rgb(64, 48, 5),
            pattern8(65, 49, 6),
        ];
        let mut paths = Vec::new();
        for (i, f) in frames.iter().enumerate() {
            let p = dir.path().join(format!("{i}.png"));
            write_png(&p, f).unwrap();
            paths.push(p);
        }
        for window in [1, 2, 8] {
            let mut source = FrameSource::open(&paths).unwrap().with_window(window);
            for f in &frames {
                let got = source.next().unwrap().unwrap();
                assert_eq!(&got, f);
                source.recycle(got);
            }
            assert!(source.next().is_none());
        }
        // One thread, one scratch, every size in turn.
        for p in paths.iter().chain(paths.iter().rev()) {
            let i: usize = p.file_stem().unwrap().to_str().unwrap().parse().unwrap();
            assert_eq!(read_image(p).unwrap(), frames[i]);
        }
    }

    #[test]
    fn staged_files_commit_with_and_without_a_sync() {
        let dir = tempfile::tempdir().unwrap();
        for sync in [false, true] {
            let names = ["a.bin", "b.bin", "c.bin"];
            let staged = names
                .iter()
                .map(|n| stage_bytes(dir.path().join(n), n.as_bytes()).unwrap())
                .collect();
            let done = commit_staged(staged, sync).unwrap();
            assert_eq!(done.len(), 3);
            for n in names {
                assert_eq!(fs::read(dir.path().join(n)).unwrap(), n.as_bytes());
                assert!(!tmp_path(&dir.path().join(n)).exists());
            }
        }
        // A rename that fails (the destination is a non-empty directory)
        // takes back the files renamed before it and leaves no temp behind.
        fs::create_dir(dir.path().join("z.bin")).unwrap();
        fs::write(dir.path().join("z.bin/keep"), b"x").unwrap();
        let staged = ["y.bin", "z.bin"]
            .iter()
            .map(|n| stage_bytes(dir.path().join(n), b"new").unwrap())
            .collect();
        assert!(commit_staged(staged, false).is_err());
        assert!(!dir.path().join("y.bin").exists());
        assert!(!tmp_path(&dir.path().join("y.bin")).exists());
        assert!(!tmp_path(&dir.path().join("z.bin")).exists());
    }

    #[test]
    fn corrupt_and_foreign_files_are_decode_errors() {
        let dir = tempfile::tempdir().unwrap();
        let good = dir.path().join("good.png");
        write_png(&good, &pattern8(16, 16, 0)).unwrap();
        let bytes = fs::read(&good).unwrap();
        let cases: [(&str, &[u8]); 4] = [
            ("truncated.png", &bytes[..bytes.len() / 2]),
            ("text.png", b"hello, world"),
            ("empty.png", b""),
            ("bad.tif", b"II*\0\xff\xff\xff\x7f"),
        ];
        for (name, data) in cases {
            let p = dir.path().join(name);
            fs::write(&p, data).unwrap();
            let err = read_image(&p).err().unwrap();
            assert!(
                matches!(err, Error::Decode { .. } | Error::Unsupported { .. }),
                "{name}: {err:?}"
            );
        }
    }

    /// A hand-made grey TIFF page header of `w`×`h` with no pixel data.
    fn tiff_bytes(w: u16, h: u16) -> Vec<u8> {
        let entries: [(u16, u16, u32); 8] = [
            (256, 3, w as u32),
            (257, 3, h as u32),
            (258, 3, 8),
            (259, 3, 1),
            (262, 3, 1),
            (273, 4, 8),
            (278, 3, h.max(1) as u32),
            (279, 4, 0),
        ];
        let mut b = b"II*\0\x08\0\0\0".to_vec();
        b.extend((entries.len() as u16).to_le_bytes());
        for (tag, ty, value) in entries {
            b.extend(tag.to_le_bytes());
            b.extend(ty.to_le_bytes());
            b.extend(1u32.to_le_bytes());
            b.extend(value.to_le_bytes());
        }
        b.extend(0u32.to_le_bytes());
        b
    }

    #[test]
    fn zero_sized_tiff_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        for (w, h) in [(0, 4), (4, 0), (0, 0)] {
            let p = dir.path().join("zero.tif");
            fs::write(&p, tiff_bytes(w, h)).unwrap();
            assert!(read_image(&p).is_err());
            if let Ok(mut source) = FrameSource::open(&[&p]) {
                assert!(source.next().unwrap().is_err());
            }
        }
    }

    #[test]
    fn float_tiff_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("depth.tif");
        let data: Vec<f32> = (0..12).map(|i| i as f32 * 0.25 - 1.0).collect();
        write_tiff_f32(&p, 4, 3, &data).unwrap();
        assert_eq!(read_tiff_f32(&p).unwrap(), (4, 3, data));
        assert!(write_tiff_f32(&p, 4, 4, &[0.0; 12]).is_err());
    }

    #[test]
    fn single_page_tiff_is_one_frame() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("one.tif");
        let f = pattern16(8, 3, 5);
        write_tiff(&p, &f).unwrap();
        let source = FrameSource::open(&[&p]).unwrap();
        assert!(!source.is_multipage());
        assert_eq!(source.collect::<Result<Vec<_>>>().unwrap(), [f]);
    }

    #[test]
    fn atomic_write_leaves_nothing_on_error() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("out.bin");
        let r = write_atomic(&p, |w| {
            w.write_all(b"partial").unwrap();
            Err(Error::InvalidParameter("boom".into()))
        });
        assert!(r.is_err());
        assert_eq!(fs::read_dir(dir.path()).unwrap().count(), 0);

        // An existing file survives a failed rewrite untouched.
        fs::write(&p, b"old").unwrap();
        let r = write_atomic(&p, |_| Err(Error::InvalidParameter("boom".into())));
        assert!(r.is_err());
        assert_eq!(fs::read(&p).unwrap(), b"old");
        assert!(!tmp_path(&p).exists());

        // A staged file dropped without a commit is removed.
        let staged = stage_png(dir.path().join("x.png"), &pattern8(3, 3, 0)).unwrap();
        assert!(tmp_path(staged.path()).exists());
        drop(staged);
        assert_eq!(fs::read_dir(dir.path()).unwrap().count(), 1);

        // Writing into a missing directory fails cleanly.
        let err = write_png(dir.path().join("no/such/dir.png"), &pattern8(3, 3, 0));
        assert!(matches!(err, Err(Error::Io { .. })));
    }

    #[test]
    fn turbo_ends_and_colorize() {
        assert_eq!(turbo(f32::NAN), turbo(0.0));
        let [r0, _, b0] = turbo(0.1);
        let [r1, _, b1] = turbo(0.9);
        assert!(b0 > r0 && r1 > b1, "blue at the bottom, red at the top");
        let depth = [0.0, 5.0, 10.0, f32::NAN];
        let conf = [1.0, 1.0, 0.0, 1.0];
        let img = colorize_depth(4, 1, &depth, Some(&conf), (0.0, 10.0)).unwrap();
        assert_eq!(img.format(), PixelFormat::Rgb8);
        let crate::frame::Pixels::Rgb8(px) = img.pixels() else {
            unreachable!()
        };
        assert_eq!(&px[..3], &turbo(0.0));
        assert_eq!(&px[9..], &[0, 0, 0]);
        let full: u32 = turbo(1.0).iter().map(|&v| v as u32).sum();
        let dim: u32 = px[6..9].iter().map(|&v| v as u32).sum();
        assert!(dim * 4 < full, "low confidence is dimmed");
        assert!(colorize_depth(2, 2, &depth[..3], None, (0.0, 1.0)).is_err());
    }
}
