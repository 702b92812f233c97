//! [`FrameSource`]: the frames of a stack, decoded ahead of the caller.

use super::decode::{file_is_tiff, open_tiff, read_frame, tiff_error, tiff_page, tiff_page_count};
use super::{discover, DiscoverOptions, Discovery};
use crate::error::{Error, Result};
use crate::frame::{Frame, Pixels};
use crossbeam_channel::{Receiver, Sender};
use std::collections::VecDeque;
use std::fs;
use std::fs::File;
use std::io::BufReader;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::{atomic, Arc, Mutex};
use tiff::decoder::Decoder as TiffDecoder;

pub(super) enum Kind {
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
    pub(super) next: usize,
    pub(super) issued: usize,
    window: usize,
    /// Frames `next..issued`: decoded (`Some`) or still in flight.
    pub(super) ready: VecDeque<Option<Result<Frame>>>,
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
    /// Lists the frames of `inputs`: image files, directories (their
    /// numbered series, [`discover`]) or one multi-page TIFF, see the module
    /// doc. Missing paths and empty directories fail here; decoding errors
    /// come from the iterator.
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

    pub(super) fn with_kind(
        kind: Kind,
        inputs: Vec<PathBuf>,
        len: usize,
        found: Vec<Discovery>,
    ) -> Self {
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
    pub(super) fn issue(&mut self) {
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
    pub(super) fn take_decoded(&mut self) -> Result<Frame> {
        while self.ready[0].is_none() {
            // The sender lives in `self`: the channel cannot disconnect.
            let (i, frame) = crate::pool::recv_helping_pool(&self.decoded_rx)
                .expect("FrameSource holds a sender");
            self.ready[i - self.next] = Some(frame);
        }
        self.ready.pop_front().flatten().expect("checked above")
    }

    pub(super) fn next_page(&mut self) -> Result<Frame> {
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
