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
//! **Conversions** into [`Frame`](crate::frame::Frame): grey 8/16 → `Gray8`/`Gray16`, RGB 8 →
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
use std::path::{Path, PathBuf};

use crate::error::Result;
#[cfg(test)]
use crate::frame::Frame;
#[cfg(test)]
use decode::luma16;
#[cfg(test)]
use std::io::Write;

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
    let all = DiscoverOptions {
        all_files: true,
        ..DiscoverOptions::default()
    };
    Ok(discover(dir, &all)?.files)
}

mod colormap;
mod decode;
mod encode;
mod metadata;
mod source;
mod staging;

pub use colormap::{colorize_depth, turbo};
pub use decode::{read_image, read_tiff_f32, tiff_page_count};
pub use encode::{
    stage_png, stage_tiff, stage_tiff_f32, write_multipage_tiff, write_png, write_tiff,
    write_tiff_f32,
};
pub use metadata::{
    metadata_swing_um, parse_imagej, parse_ome, stack_metadata, tiff_metadata, unit_um,
    StackMetadata,
};
pub use source::{load_frames, FrameSource};
pub use staging::{commit_staged, stage, stage_bytes, tmp_path, write_atomic, Staged};

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::Error;
    use crate::frame::PixelFormat;
    use std::fs;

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
