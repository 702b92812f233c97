//! The acquisition front end: z binning and sweep segmentation on scripted z
//! sequences, z-tagged pushes against the plane-indexed stacker, strided
//! against packed buffers, the back-pressure policies under a deliberately
//! slow worker, the latency bound on a fake clock and a deliberately slow
//! stacker, close semantics, and a `push` that neither blocks nor allocates
//! when it must not.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use allfocus::acquire::{
    AcquireConfig, Action, BackPressure, Clock, Duplicates, MaxLatency, OnClose, OutOfRange,
    Pipeline, Pushed, Segmenter, Skip, Stats, StridedFrame, SweepDirection, SweepEnd, SweepResult,
    Work, WorkHook, ZBins,
};
use allfocus::{Backend, Error, Frame, PixelFormat, Pixels, StackConfig, StackResult, Stacker};

mod common;
use common::Rng;

// ---------------------------------------------------------------------------
// An allocator that counts allocations made by the current thread.

struct Counting;

thread_local! {
    static ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let _ = ALLOCATIONS.try_with(|c| c.set(c.get() + 1));
        // SAFETY: forwarded to the system allocator with the same layout.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: as above.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, size: usize) -> *mut u8 {
        let _ = ALLOCATIONS.try_with(|c| c.set(c.get() + 1));
        // SAFETY: as above.
        unsafe { System.realloc(ptr, layout, size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn allocations() -> u64 {
    ALLOCATIONS.with(|c| c.get())
}

// ---------------------------------------------------------------------------
// Helpers.

/// Deterministic noise frames whose contrast varies with the plane, so that
/// every pixel has a clear best plane.
fn frames(w: u32, h: u32, n: usize, format: PixelFormat, seed: u64) -> Vec<Frame> {
    let mut rng = Rng::new(seed);
    let mut next = move || rng.next_u64();
    let px = (w * h) as usize;
    (0..n)
        .map(|k| {
            let gain = 1 + (k * 7 + seed as usize) % 5;
            let mut sample = || (64 + (next() % 26) as usize * gain) as u32;
            match format {
                PixelFormat::Gray8 => Frame::gray8(w, h, (0..px).map(|_| sample() as u8).collect()),
                PixelFormat::Gray16 => {
                    Frame::gray16(w, h, (0..px).map(|_| (sample() * 200) as u16).collect())
                }
                PixelFormat::Rgb8 => {
                    Frame::rgb8(w, h, (0..3 * px).map(|_| sample() as u8).collect())
                }
            }
            .unwrap()
        })
        .collect()
}

/// A 3×3 box blur of a Gray8 frame: the same scene, less sharp.
fn blurred(f: &Frame) -> Frame {
    let (w, h) = (f.width() as usize, f.height() as usize);
    let Pixels::Gray8(p) = f.pixels() else {
        panic!("gray8 only")
    };
    let at = |x: isize, y: isize| {
        p[(y.clamp(0, h as isize - 1) as usize) * w + x.clamp(0, w as isize - 1) as usize] as u32
    };
    let mut out = vec![0u8; w * h];
    for y in 0..h as isize {
        for x in 0..w as isize {
            let s: u32 = (-1..=1)
                .flat_map(|j| (-1..=1).map(move |i| (i, j)))
                .map(|(i, j)| at(x + i, y + j))
                .sum();
            out[y as usize * w + x as usize] = (s / 9) as u8;
        }
    }
    Frame::gray8(f.width(), f.height(), out).unwrap()
}

fn stack_config(w: u32, h: u32, format: PixelFormat, planes: usize) -> StackConfig {
    StackConfig::new(w, h, format, planes).with_swing(planes as f32 * 2.0)
}

/// A config whose bins are centred on z = 2k µm (d = 2 µm).
fn acquire_config(stack: StackConfig) -> AcquireConfig {
    let mut c = AcquireConfig::new(stack);
    c.z0_um = -1.0;
    c.back_pressure = BackPressure::Block;
    c
}

/// The plane-indexed reference: the stacker fed the same frames directly.
fn reference(stack: StackConfig, pushes: &[(&Frame, usize)]) -> StackResult {
    let mut s = Stacker::new(stack, Backend::Cpu).unwrap();
    for &(f, k) in pushes {
        s.push(f, k).unwrap();
    }
    s.finish().unwrap()
}

fn push_all<'a>(p: &mut Pipeline, frames: impl IntoIterator<Item = (&'a Frame, f32)>) {
    for (f, z) in frames {
        p.push(f, z).unwrap();
    }
}

// ---------------------------------------------------------------------------
// Segmentation on scripted z sequences.

fn segmenter(planes: usize, duplicates: Duplicates, oor: OutOfRange) -> Segmenter {
    let bins = ZBins::new(-0.5, planes as f32, planes).unwrap(); // d = 1, centres at k
    Segmenter::new(bins, None, duplicates, oor).unwrap()
}

/// (sweep, plane) of each stacked frame, and the ends, for a z script.
#[derive(Debug, Default, PartialEq)]
struct Script {
    stacked: Vec<(u64, usize)>,
    skipped: Vec<(usize, Skip)>,
    ends: Vec<(u64, SweepEnd, SweepDirection)>,
}

fn run_script(s: &mut Segmenter, zs: &[f32]) -> Script {
    let mut out = Script::default();
    for (i, &z) in zs.iter().enumerate() {
        let step = s.step(z);
        if let Some(e) = step.ended_before {
            out.ends.push((e.sweep, e.end, e.direction));
        }
        match step.action {
            Action::Stack { sweep, plane, .. } => out.stacked.push((sweep, plane)),
            Action::Skip(why) => out.skipped.push((i, why)),
        }
        if let Some(e) = step.ends_after {
            out.ends.push((e.sweep, e.end, e.direction));
        }
    }
    out
}

#[test]
fn up_and_down_sweeps_end_on_their_last_frame() {
    let mut s = segmenter(5, Duplicates::KeepSharper, OutOfRange::Drop);
    let zs = [0.0, 1.0, 2.0, 3.0, 4.0, 4.0, 3.0, 2.0, 1.0, 0.0];
    let r = run_script(&mut s, &zs);
    let up: Vec<_> = (0..5).map(|k| (0, k)).collect();
    let down: Vec<_> = (0..5).rev().map(|k| (1, k)).collect();
    assert_eq!(r.stacked, [up, down].concat());
    assert_eq!(
        r.ends,
        [
            (0, SweepEnd::Complete, SweepDirection::Up),
            (1, SweepEnd::Complete, SweepDirection::Down)
        ]
    );
    assert!(r.skipped.is_empty());
}

#[test]
fn jitter_within_the_hysteresis_is_no_reversal() {
    let mut s = segmenter(10, Duplicates::KeepSharper, OutOfRange::Drop);
    // ±0.4 µm of jitter on 1 µm planes (hysteresis 0.5), a turnaround at 7.
    let jitter = [0.3, -0.4, 0.2, 0.4, -0.3, 0.1, -0.2, 0.4];
    let mut zs: Vec<f32> = (0..8).map(|k| k as f32 + jitter[k]).collect();
    zs.extend((0..7).rev().map(|k| k as f32 - jitter[k] * 0.5));
    let r = run_script(&mut s, &zs);
    let planes: Vec<usize> = r.stacked.iter().map(|&(_, k)| k).collect();
    assert_eq!(
        planes,
        [(0..8).collect::<Vec<_>>(), (0..7).rev().collect()].concat()
    );
    assert_eq!(
        r.ends,
        [
            (0, SweepEnd::Reversal, SweepDirection::Up),
            (1, SweepEnd::EndPlane, SweepDirection::Down)
        ]
    );
    assert!(r.stacked[..8].iter().all(|&(sw, _)| sw == 0));
    assert!(r.stacked[8..].iter().all(|&(sw, _)| sw == 1));
}

#[test]
fn a_skipped_plane_and_a_sweep_cut_short() {
    let mut s = segmenter(6, Duplicates::KeepSharper, OutOfRange::Drop);
    // Up without plane 3; then down, cut short by z leaving the range below
    // the bottom before plane 0; then a camera that starts mid-sweep.
    let zs = [
        0.0, 1.0, 2.0, 4.0, 5.0, 4.0, 3.0, 2.0, -3.0, -2.5, 3.0, 4.0, 5.0,
    ];
    let r = run_script(&mut s, &zs);
    assert_eq!(
        r.stacked,
        vec![
            (0, 0),
            (0, 1),
            (0, 2),
            (0, 4),
            (0, 5),
            (1, 4),
            (1, 3),
            (1, 2),
            (2, 3),
            (2, 4),
            (2, 5)
        ]
    );
    assert_eq!(
        r.ends,
        [
            (0, SweepEnd::EndPlane, SweepDirection::Up),
            (1, SweepEnd::LeftRange, SweepDirection::Down),
            (2, SweepEnd::EndPlane, SweepDirection::Up)
        ]
    );
    assert_eq!(r.skipped, [(8, Skip::OutOfRange), (9, Skip::OutOfRange)]);
}

#[test]
fn out_of_range_frames_are_dropped_or_clamped() {
    let zs = [f32::NAN, -4.0, 0.0, 1.0, 2.0, 9.0, 3.0];
    let mut drop = segmenter(4, Duplicates::KeepSharper, OutOfRange::Drop);
    let r = run_script(&mut drop, &zs);
    assert_eq!(r.stacked, [(0, 0), (0, 1), (0, 2), (1, 3)]);
    assert_eq!(
        r.skipped,
        [
            (0, Skip::OutOfRange),
            (1, Skip::OutOfRange),
            (5, Skip::OutOfRange)
        ]
    );
    assert_eq!(r.ends[0], (0, SweepEnd::LeftRange, SweepDirection::Up));

    let mut clamp = segmenter(4, Duplicates::KeepFirst, OutOfRange::Clamp);
    let r = run_script(&mut clamp, &zs);
    // -4 clamps to plane 0, 9 to plane 3 (ending the up-sweep), and the
    // frame at 3 starts the next sweep on plane 3.
    assert_eq!(r.skipped, [(0, Skip::OutOfRange), (2, Skip::Duplicate)]);
    assert_eq!(r.stacked, [(0, 0), (0, 1), (0, 2), (0, 3), (1, 3)]);
    assert_eq!(r.ends, [(0, SweepEnd::Complete, SweepDirection::Up)]);
}

#[test]
fn duplicates_follow_the_policy() {
    // Plane 1 twice in a row, then plane 1 again after plane 2
    // (1.4 is back in plane 1 but within the hysteresis of 1.6: no reversal.)
    let zs = [0.0, 1.0, 1.2, 1.6, 1.4, 3.0];
    let mut sharper = segmenter(4, Duplicates::KeepSharper, OutOfRange::Drop);
    let mut steps = Vec::new();
    for &z in &zs {
        steps.push(sharper.step(z).action);
    }
    assert_eq!(
        steps[2],
        Action::Stack {
            sweep: 0,
            plane: 1,
            replaces: true
        }
    );
    assert_eq!(steps[4], Action::Skip(Skip::Duplicate));
    let mut first = segmenter(4, Duplicates::KeepFirst, OutOfRange::Drop);
    let r = run_script(&mut first, &zs);
    assert_eq!(r.skipped, [(2, Skip::Duplicate), (4, Skip::Duplicate)]);
    assert_eq!(r.ends, [(0, SweepEnd::Complete, SweepDirection::Up)]);
}

#[test]
fn turnaround_frames_start_the_next_sweep() {
    // A piezo that dwells at the top: the dwell frames belong to the down-sweep.
    let mut s = segmenter(4, Duplicates::KeepSharper, OutOfRange::Drop);
    let r = run_script(&mut s, &[0.0, 1.0, 2.0, 3.0, 3.1, 3.2, 2.0, 1.0, 0.0]);
    assert_eq!(
        r.stacked,
        [
            (0, 0),
            (0, 1),
            (0, 2),
            (0, 3),
            (1, 3),
            (1, 3),
            (1, 2),
            (1, 1),
            (1, 0)
        ]
    );
    assert_eq!(r.ends[1], (1, SweepEnd::Complete, SweepDirection::Down));
}

// ---------------------------------------------------------------------------
// The pipeline against the stacker fed directly.

#[test]
fn z_tagged_pushes_equal_plane_indexed_results() {
    let (w, h, n) = (40, 30, 12);
    let stack = stack_config(w, h, PixelFormat::Gray8, n);
    let f = frames(w, h, n, PixelFormat::Gray8, 3);
    let mut p = Pipeline::new(acquire_config(stack)).unwrap();
    let jitter = |k: usize| ((k * 5) % 7) as f32 * 0.1 - 0.3;
    // Up (complete), down without plane 4 (ends on plane 0), up cut short at
    // plane 6 by a reversal, and the down-sweep that follows, closed early.
    let up: Vec<usize> = (0..n).collect();
    let down: Vec<usize> = (0..n).rev().filter(|&k| k != 4).collect();
    let short: Vec<usize> = (0..=6).collect();
    let back: Vec<usize> = vec![5, 4, 3];
    for order in [&up, &down, &short, &back] {
        push_all(
            &mut p,
            order.iter().map(|&k| (&f[k], 2.0 * k as f32 + jitter(k))),
        );
    }
    let closed = p.close().unwrap();
    let got: Vec<&SweepResult> = closed.results.iter().collect();
    assert_eq!(got.len(), 4);
    let ends: Vec<SweepEnd> = got.iter().map(|r| r.end).collect();
    assert_eq!(
        ends,
        [
            SweepEnd::Complete,
            SweepEnd::EndPlane,
            SweepEnd::Reversal,
            SweepEnd::Closed
        ]
    );
    for (r, order) in got.iter().zip([&up, &down, &short, &back]) {
        let pushes: Vec<(&Frame, usize)> = order.iter().map(|&k| (&f[k], k)).collect();
        assert_eq!(r.result, reference(stack, &pushes), "sweep {}", r.sweep);
    }
    assert_eq!(got[1].direction, SweepDirection::Down);
    assert_eq!(got[1].result.planes_pushed as usize, n - 1);
    assert_eq!(closed.stats.unaccounted(), 0);
    assert_eq!(closed.stats.frames_stacked, (n + n - 1 + 7 + 3) as u64);
}

#[test]
fn simulated_sweeps_equal_the_stacker() {
    use allfocus::sim::{self, Direction, SimConfig};
    let cfg = SimConfig {
        width: 64,
        height: 48,
        frame: 1,
        vibration_um: 0.2,
        direction: Direction::Down,
        ..SimConfig::default()
    };
    let stack = sim::render(&cfg).unwrap();
    let mut c = AcquireConfig::new(stack.stack_config());
    c.z0_um = -stack.truth.plane_um as f32 / 2.0;
    c.back_pressure = BackPressure::Block;
    let mut p = Pipeline::new(c).unwrap();
    for (frame, &z) in stack.frames.iter().zip(&stack.truth.plane_z_um) {
        assert!(matches!(
            p.push(frame, z as f32).unwrap(),
            Pushed::Queued { .. }
        ));
    }
    let r = p.recv().unwrap();
    assert_eq!(
        (r.end, r.direction),
        (SweepEnd::Complete, SweepDirection::Down)
    );
    assert_eq!(r.result, stack.run_stacker(Backend::Cpu).unwrap());
}

#[test]
fn keep_sharper_keeps_the_sharp_frame_of_a_pair() {
    let (w, h, n) = (32, 24, 6);
    let stack = stack_config(w, h, PixelFormat::Gray8, n);
    let f = frames(w, h, n, PixelFormat::Gray8, 11);
    let soft: Vec<Frame> = f.iter().map(blurred).collect();
    let run = |duplicates: Duplicates| {
        let mut c = acquire_config(stack);
        c.duplicates = duplicates;
        let mut p = Pipeline::new(c).unwrap();
        // Plane 2: blurred then sharp; plane 4: sharp then blurred.
        for k in 0..n {
            let z = 2.0 * k as f32;
            match k {
                2 => push_all(&mut p, [(&soft[k], z - 0.2), (&f[k], z + 0.2)]),
                4 => push_all(&mut p, [(&f[k], z - 0.2), (&soft[k], z + 0.2)]),
                _ => push_all(&mut p, [(&f[k], z)]),
            }
        }
        let closed = p.close().unwrap();
        assert_eq!(closed.results.len(), 1);
        (closed.results[0].result.clone(), closed.stats)
    };
    let (sharper, stats) = run(Duplicates::KeepSharper);
    let pushes: Vec<(&Frame, usize)> = (0..n).map(|k| (&f[k], k)).collect();
    assert_eq!(sharper, reference(stack, &pushes));
    assert_eq!(
        (stats.duplicates_replaced, stats.duplicates_dropped),
        (2, 0)
    );
    let (first, stats) = run(Duplicates::KeepFirst);
    let pushes: Vec<(&Frame, usize)> = (0..n)
        .map(|k| (if k == 2 { &soft[k] } else { &f[k] }, k))
        .collect();
    assert_eq!(first, reference(stack, &pushes));
    assert_eq!(
        (stats.duplicates_replaced, stats.duplicates_dropped),
        (0, 2)
    );
    assert_eq!(stats.unaccounted(), 0);
}

/// Copies a frame into a buffer with `pad` junk bytes after every row.
fn padded(f: &Frame, pad: usize) -> (Vec<u8>, usize) {
    let bytes: &[u8] = match f.pixels() {
        Pixels::Gray8(v) | Pixels::Rgb8(v) => v,
        Pixels::Gray16(v) => bytemuck::cast_slice(v),
    };
    let row = bytes.len() / f.height() as usize;
    let stride = row + pad;
    let mut out = vec![0xA5u8; stride * f.height() as usize - pad];
    for (y, r) in bytes.chunks_exact(row).enumerate() {
        out[y * stride..][..row].copy_from_slice(r);
    }
    (out, stride)
}

#[test]
fn strided_input_equals_packed_input() {
    for format in [PixelFormat::Gray8, PixelFormat::Gray16, PixelFormat::Rgb8] {
        let (w, h, n) = (29, 17, 5);
        let stack = stack_config(w, h, format, n);
        let f = frames(w, h, n, format, 5);
        let mut packed = Pipeline::new(acquire_config(stack)).unwrap();
        let mut strided = Pipeline::new(acquire_config(stack)).unwrap();
        for (k, frame) in f.iter().enumerate() {
            let z = 2.0 * k as f32;
            packed.push(frame, z).unwrap();
            // An odd padding, so Gray16 rows start unaligned.
            let (buf, stride) = padded(frame, 7);
            let view = StridedFrame::new(&buf, w, h, stride, format).unwrap();
            strided.push(view, z).unwrap();
        }
        let a = packed.recv().unwrap().result;
        let b = strided.recv().unwrap().result;
        assert_eq!(a, b, "{format:?}");
        let pushes: Vec<(&Frame, usize)> = f.iter().zip(0..).collect();
        assert_eq!(a, reference(stack, &pushes), "{format:?}");
    }
}

#[test]
fn bad_frames_and_configs_are_typed_errors() {
    let stack = stack_config(16, 8, PixelFormat::Gray8, 4);
    let mut p = Pipeline::new(acquire_config(stack)).unwrap();
    let small = Frame::gray8(8, 8, vec![0; 64]).unwrap();
    assert!(matches!(
        p.push(&small, 0.0),
        Err(Error::SizeMismatch { .. })
    ));
    let rgb = Frame::rgb8(16, 8, vec![0; 16 * 8 * 3]).unwrap();
    assert!(matches!(
        p.push(&rgb, 0.0),
        Err(Error::FormatMismatch { .. })
    ));
    let buf = vec![0u8; 100];
    assert!(matches!(
        StridedFrame::new(&buf, 16, 8, 16, PixelFormat::Gray8),
        Err(Error::BufferLength {
            want: 128,
            got: 100
        })
    ));
    assert!(matches!(
        StridedFrame::new(&buf, 16, 4, 15, PixelFormat::Gray8),
        Err(Error::InvalidParameter(_))
    ));
    assert_eq!(p.stats().frames_in, 0);
    p.shutdown().unwrap();
    let ok = Frame::gray8(16, 8, vec![0; 128]).unwrap();
    assert!(matches!(p.push(&ok, 0.0), Err(Error::Stopped(_))));
    assert!(matches!(p.recv(), Err(Error::Stopped(_))));

    for bad in [
        AcquireConfig {
            ring_frames: 3,
            ..acquire_config(stack)
        },
        AcquireConfig {
            min_planes: 0,
            ..acquire_config(stack)
        },
        AcquireConfig {
            hysteresis_um: Some(-1.0),
            ..acquire_config(stack)
        },
        AcquireConfig {
            z0_um: f32::INFINITY,
            ..acquire_config(stack)
        },
        AcquireConfig {
            result_queue: 0,
            ..acquire_config(stack)
        },
    ] {
        assert!(
            matches!(Pipeline::new(bad.clone()), Err(Error::InvalidParameter(_))),
            "{bad:?}"
        );
    }
}

#[test]
fn close_emits_or_discards_the_sweep_in_progress() {
    let stack = stack_config(16, 12, PixelFormat::Gray8, 8);
    let f = frames(16, 12, 8, PixelFormat::Gray8, 2);
    for on_close in [OnClose::Emit, OnClose::Discard] {
        let mut c = acquire_config(stack);
        c.on_close = on_close;
        let mut p = Pipeline::new(c).unwrap();
        push_all(&mut p, (0..3).map(|k| (&f[k], 2.0 * k as f32)));
        let closed = p.close().unwrap();
        let s = closed.stats;
        assert_eq!(s.unaccounted(), 0);
        match on_close {
            OnClose::Emit => {
                assert_eq!(closed.results.len(), 1);
                assert_eq!(closed.results[0].end, SweepEnd::Closed);
                assert_eq!(closed.results[0].result.planes_pushed, 3);
            }
            OnClose::Discard => {
                assert!(closed.results.is_empty());
                assert_eq!(
                    (s.sweeps_discarded, s.discarded_frames, s.frames_stacked),
                    (1, 1, 2)
                );
            }
        }
    }
    // end_sweep, and sweeps below min_planes.
    let mut c = acquire_config(stack);
    c.min_planes = 3;
    let mut p = Pipeline::new(c).unwrap();
    push_all(&mut p, (0..2).map(|k| (&f[k], 2.0 * k as f32)));
    p.end_sweep();
    push_all(&mut p, (0..4).map(|k| (&f[k], 2.0 * k as f32)));
    p.end_sweep();
    let closed = p.close().unwrap();
    assert_eq!(closed.results.len(), 1);
    assert_eq!(closed.results[0].end, SweepEnd::Forced);
    assert_eq!(closed.results[0].result.planes_pushed, 4);
    assert_eq!(closed.stats.sweeps_discarded, 1);
}

// ---------------------------------------------------------------------------
// Back-pressure under a deliberately slow worker.

/// Pushes one up-sweep of `n` planes (slowly) into a pipeline with a ring of 4
/// frames whose result callback then stalls for `stall`, and while it
/// stalls, `sweeps − 1` more as fast as possible. Returns (sweep, planes) of
/// every result, the stats and the longest of those pushes.
fn slow_worker(
    policy: BackPressure,
    n: usize,
    sweeps: usize,
    stall: Duration,
) -> (Vec<(u64, u32)>, allfocus::acquire::Stats, Duration) {
    let stack = stack_config(24, 16, PixelFormat::Gray8, n);
    let f = frames(24, 16, n, PixelFormat::Gray8, 9);
    let mut c = acquire_config(stack);
    c.back_pressure = policy;
    c.ring_frames = 4;
    // The ring's policies alone (the latency bound has tests of its own).
    c.max_latency = MaxLatency::Unbounded;
    let seen = Arc::new(Mutex::new(Vec::new()));
    let log = seen.clone();
    let (entered, stalled) = std::sync::mpsc::channel();
    let mut p = Pipeline::with_callback(c, move |r: &SweepResult| {
        log.lock().unwrap().push((r.sweep, r.result.planes_pushed));
        let _ = entered.send(());
        std::thread::sleep(stall);
    })
    .unwrap();
    // The first sweep slowly enough for the worker to keep up.
    for (k, frame) in f.iter().enumerate() {
        p.push(frame, 2.0 * k as f32).unwrap();
        std::thread::sleep(Duration::from_millis(10));
    }
    stalled.recv_timeout(Duration::from_secs(20)).unwrap();
    let mut longest = Duration::ZERO;
    for _ in 1..sweeps {
        for (k, frame) in f.iter().enumerate() {
            let t = Instant::now();
            p.push(frame, 2.0 * k as f32).unwrap();
            longest = longest.max(t.elapsed());
        }
    }
    let stats = p.close().unwrap().stats;
    let seen = seen.lock().unwrap().clone();
    (seen, stats, longest)
}

#[test]
fn block_drops_nothing_and_waits() {
    let stall = Duration::from_millis(40);
    let (seen, s, longest) = slow_worker(BackPressure::Block, 8, 4, stall);
    assert_eq!(seen, [(0, 8), (1, 8), (2, 8), (3, 8)]);
    assert_eq!(
        (s.dropped_frames, s.sweeps_dropped, s.frames_stacked),
        (0, 0, 32)
    );
    assert!(s.blocked_pushes > 0 && s.blocked_us > 0, "{s:?}");
    assert!(longest >= stall / 2, "push never waited: {longest:?}");
    assert_eq!(s.unaccounted(), 0);
}

#[test]
fn drop_newest_frame_never_blocks_and_counts_every_drop() {
    let stall = Duration::from_millis(150);
    let (seen, s, longest) = slow_worker(BackPressure::DropNewestFrame, 8, 6, stall);
    // The 4 free buffers take the first half of sweep 1; everything after is
    // dropped, and sweep 1 comes out with 4 of its 8 planes.
    assert_eq!(seen, [(0, 8), (1, 4)]);
    assert_eq!(
        (s.dropped_frames, s.sweeps_dropped, s.blocked_pushes),
        (36, 0, 0)
    );
    assert!(longest < stall / 3, "a push waited {longest:?}");
    assert_eq!(s.frames_in, 48);
    assert_eq!(s.unaccounted(), 0, "{s:?}");
}

#[test]
fn drop_oldest_sweep_never_blocks_and_keeps_results_whole() {
    let stall = Duration::from_millis(150);
    let (seen, s, longest) = slow_worker(BackPressure::DropOldestSweep, 4, 6, stall);
    // Each new sweep evicts the previous one from the ring: the freshest,
    // whole, comes out after the stall.
    assert_eq!(seen, [(0, 4), (5, 4)]);
    assert_eq!(
        (s.sweeps_dropped, s.dropped_frames, s.blocked_pushes),
        (4, 16, 0)
    );
    assert!(longest < stall / 3, "a push waited {longest:?}");
    assert_eq!(s.unaccounted(), 0, "{s:?}");
}

#[test]
fn drop_oldest_sweep_drops_a_sweep_too_long_for_the_ring_whole() {
    let stall = Duration::from_millis(150);
    let (seen, s, _) = slow_worker(BackPressure::DropOldestSweep, 8, 3, stall);
    // Sweeps of 8 cannot fit in 4 buffers: each is dropped whole as soon as
    // it overflows, never delivered with holes.
    assert_eq!(seen, [(0, 8)]);
    assert_eq!((s.sweeps_dropped, s.dropped_frames), (2, 16));
    assert_eq!(s.unaccounted(), 0, "{s:?}");
}

#[test]
fn a_slow_reader_loses_the_oldest_results_counted() {
    let stack = stack_config(16, 12, PixelFormat::Gray8, 4);
    let f = frames(16, 12, 4, PixelFormat::Gray8, 4);
    let mut c = acquire_config(stack);
    c.result_queue = 1;
    let mut p = Pipeline::new(c).unwrap();
    for _ in 0..5 {
        push_all(&mut p, (0..4).map(|k| (&f[k], 2.0 * k as f32)));
    }
    let closed = p.close().unwrap();
    let s = closed.stats;
    assert_eq!(s.sweeps_out, 5);
    assert_eq!(closed.results.len() as u64 + s.results_dropped, 5);
    assert_eq!(closed.results.last().unwrap().sweep, 4);
}

#[test]
fn push_does_not_allocate() {
    let n = 8;
    let stack = stack_config(32, 16, PixelFormat::Gray8, n);
    let f = frames(32, 16, n, PixelFormat::Gray8, 6);
    for policy in [
        BackPressure::Block,
        BackPressure::DropOldestSweep,
        BackPressure::DropNewestFrame,
    ] {
        let mut c = acquire_config(stack);
        c.back_pressure = policy;
        c.ring_frames = 4;
        let mut p =
            Pipeline::with_callback(c, |_| std::thread::sleep(Duration::from_millis(2))).unwrap();
        let before = allocations();
        for _ in 0..20 {
            for (k, frame) in f.iter().enumerate() {
                p.push(frame, 2.0 * k as f32).unwrap();
            }
        }
        assert_eq!(allocations() - before, 0, "{policy:?}");
        p.close().unwrap();
    }
}

// ---------------------------------------------------------------------------
// The latency bound, on a fake clock and a deliberately slow stacker.

/// Fake time: the test sets it while pushing; the worker's reads wait until
/// the test opens the gate, and from then on only the worker's (fake) work
/// advances it, so every decision is the same on every run.
struct FakeTime {
    base: Instant,
    ns: AtomicU64,
    open: AtomicBool,
}

impl FakeTime {
    fn new() -> Arc<Self> {
        Arc::new(FakeTime {
            base: Instant::now(),
            ns: AtomicU64::new(0),
            open: AtomicBool::new(false),
        })
    }

    fn set(&self, t: Duration) {
        self.ns.store(t.as_nanos() as u64, Ordering::SeqCst);
    }

    fn advance(&self, d: Duration) {
        self.ns.fetch_add(d.as_nanos() as u64, Ordering::SeqCst);
    }

    fn clock(self: &Arc<Self>) -> Clock {
        let t = self.clone();
        Clock::new(move || {
            if std::thread::current().name() == Some("allfocus-acquire") {
                while !t.open.load(Ordering::SeqCst) {
                    std::thread::yield_now();
                }
            }
            t.base + Duration::from_nanos(t.ns.load(Ordering::SeqCst))
        })
    }

    /// A stacker taking `frame` per frame and `finish` per finish.
    fn slow_stacker(self: &Arc<Self>, frame: Duration, finish: Duration) -> WorkHook {
        let t = self.clone();
        WorkHook::new(move |w| {
            t.advance(match w {
                Work::Frame => frame,
                Work::Finish => finish,
            })
        })
    }
}

const MS: Duration = Duration::from_millis(1);

/// Eight up-sweeps of 8 planes pushed 1 ms apart (a sweep period of 8 ms)
/// while the worker is held, as if descheduled, then the worker released at
/// t = 63 ms with a stacker taking 0.5 ms a frame and 1 ms a finish: it
/// cannot deliver the old sweeps in time. Returns the results and the stats.
fn stalled_worker(policy: BackPressure, max: MaxLatency) -> (Vec<SweepResult>, Stats) {
    let n = 8;
    let stack = stack_config(16, 12, PixelFormat::Gray8, n);
    let f = frames(16, 12, n, PixelFormat::Gray8, 3);
    let time = FakeTime::new();
    let mut c = acquire_config(stack);
    c.back_pressure = policy;
    c.duplicates = Duplicates::KeepFirst;
    c.ring_frames = 128;
    c.result_queue = 16;
    c.max_latency = max;
    c.clock = time.clock();
    c.work_hook = Some(time.slow_stacker(MS / 2, MS));
    let mut p = Pipeline::new(c).unwrap();
    for i in 0..8 * n {
        time.set(i as u32 * MS);
        let k = i % n;
        p.push(&f[k], 2.0 * k as f32).unwrap();
    }
    time.open.store(true, Ordering::SeqCst);
    let closed = p.close().unwrap();
    (closed.results, closed.stats)
}

fn swept(results: &[SweepResult]) -> Vec<(u64, u32)> {
    results
        .iter()
        .map(|r| (r.sweep, r.result.planes_pushed))
        .collect()
}

#[test]
fn late_sweeps_are_shed_early_and_every_result_is_in_time() {
    let bound = 16 * MS;
    for policy in [BackPressure::DropOldestSweep, BackPressure::DropNewestFrame] {
        let (results, s) = stalled_worker(policy, MaxLatency::Within(bound));
        // Sweeps 0-5 would come 23-56 ms after their last frame: shed at
        // their first frame, before any work. Sweeps 6 and 7 come whole.
        assert_eq!(swept(&results), [(6, 8), (7, 8)], "{policy:?}");
        for r in &results {
            assert!(r.latency() <= bound, "{policy:?}: {:?}", r.latency());
        }
        assert_eq!(s.shed_sweeps, 6, "{s:?}");
        assert_eq!(s.sweeps_dropped, 6);
        assert_eq!((s.dropped_frames, s.frames_stacked), (48, 16));
        assert_eq!(s.unaccounted(), 0, "{s:?}");
    }
}

#[test]
fn without_a_bound_or_under_block_every_sweep_comes_late() {
    for (policy, max) in [
        (BackPressure::DropOldestSweep, MaxLatency::Unbounded),
        (BackPressure::Block, MaxLatency::Within(16 * MS)),
    ] {
        let (results, s) = stalled_worker(policy, max);
        assert_eq!(results.len(), 8, "{policy:?}");
        assert_eq!(
            (s.shed_sweeps, s.sweeps_dropped, s.dropped_frames),
            (0, 0, 0)
        );
        // Sweep 0: its last frame at 7 ms, its result after 64 frames and
        // a finish, from 63 ms on.
        assert_eq!(
            results[0].latency(),
            56 * MS + 8 * MS / 2 + MS,
            "{policy:?}"
        );
    }
}

#[test]
fn the_default_bound_is_two_measured_sweep_periods() {
    let (results, s) = stalled_worker(BackPressure::DropOldestSweep, MaxLatency::TwoSweeps);
    // Sweep 0 is delivered late: the period is known only once a second
    // sweep has started. Then the bound is 16 ms and sweeps 1-6 are shed.
    assert_eq!(swept(&results), [(0, 8), (7, 8)]);
    assert!(
        results[1].latency() <= 16 * MS,
        "{:?}",
        results[1].latency()
    );
    assert_eq!((s.shed_sweeps, s.unaccounted()), (6, 0));
}

/// Share of pixels inside `rect` whose k* equals `b`'s, and the AIF's PSNR
/// against `b`'s there, dB.
fn agreement(a: &StackResult, b: &StackResult, rect: [u32; 4]) -> (f64, f64) {
    let [x0, y0, w, h] = rect.map(|v| v as usize);
    let (Pixels::Gray8(pa), Pixels::Gray8(pb)) = (a.aif.pixels(), b.aif.pixels()) else {
        panic!("8-bit AIFs expected");
    };
    let (mut near, mut se) = (0usize, 0f64);
    for y in y0..y0 + h {
        for x in x0..x0 + w {
            let i = y * a.width as usize + x;
            near += usize::from(a.index[i] == b.index[i]);
            se += (pa[i] as f64 - pb[i] as f64).powi(2);
        }
    }
    let count = (w * h) as f64;
    let psnr = 10.0 * (255.0f64.powi(2) / (se / count).max(1e-9)).log10();
    (near as f64 / count, psnr)
}

#[test]
fn a_calibrated_table_undoes_the_breathing_of_every_sweep() {
    use allfocus::acquire::live::{CameraOptions, SimCamera};
    use allfocus::align::table::{self, AlignTable};
    use allfocus::align::AlignOptions;
    let camera = |breathing_pct| {
        SimCamera::render(&CameraOptions {
            size: 128,
            frame: 1,
            breathing_pct,
            ..CameraOptions::default()
        })
        .unwrap()
    };
    let (still, breathing) = (camera(0.0), camera(1.0));
    let n = breathing.stack_config().planes;
    let d = breathing.stack_config().plane_um();
    // One (up) sweep calibrates the table, as `allfocus align --calibrate`.
    let sweep: Vec<(Frame, usize)> = (0..n as u64)
        .map(|i| {
            let (f, z) = breathing.frame(i);
            (f.clone(), (z / d).round() as usize)
        })
        .collect();
    let frames: Vec<Frame> = sweep.iter().map(|(f, _)| f.clone()).collect();
    let a = table::estimate_frames(&frames, &|i| sweep[i].1, &AlignOptions::default()).unwrap();
    let t = Arc::new(AlignTable::from_alignment(&a).unwrap());
    assert!(t.max_corner_shift(0) > 5.0, "{}", t.max_corner_shift(0));
    let run = |camera: &SimCamera, table: Option<Arc<AlignTable>>| {
        let mut c = camera.acquire_config();
        c.back_pressure = BackPressure::Block;
        c.align_table = table;
        let mut p = Pipeline::new(c).unwrap();
        // Up, down, up: every sweep after the calibration one too.
        for i in 0..3 * n as u64 {
            let (f, z) = camera.frame(i);
            assert!(matches!(p.push(f, z).unwrap(), Pushed::Queued { .. }));
        }
        let closed = p.close().unwrap();
        assert_eq!(closed.stats.worker_errors, 0);
        let results: Vec<StackResult> = closed.results.into_iter().map(|r| r.result).collect();
        assert_eq!(results.len(), 3);
        results
    };
    let truth = run(&still, None);
    let aligned = run(&breathing, Some(t));
    let raw = run(&breathing, None);
    // Inside the rectangle every plane covers (the rest repeats borders).
    let rect = a.common_rect;
    for s in 0..3 {
        let (near_t, psnr_t) = agreement(&aligned[s], &truth[s], rect);
        let (near_r, psnr_r) = agreement(&raw[s], &truth[s], rect);
        println!(
            "sweep {s}: k* agrees on {near_t:.3} with the table, {near_r:.3} without; \
             AIF PSNR {psnr_t:.1} dB, {psnr_r:.1} dB"
        );
        // Measured: 0.92–0.93 and 35 dB with the table, 0.78 and 25 dB
        // without (128², N = 30, 1 % a plane: corners move by up to 13 px).
        assert!(near_t > 0.88 && psnr_t > 32.0, "with the table");
        assert!(near_r < 0.85 && psnr_r < 28.0, "without the table");
    }
}
