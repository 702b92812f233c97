//! CPU twins of the five shaders, written loop for loop like the WGSL so the
//! two can be read side by side, one file per shader named after it
//! (`twin/iqm.rs` beside `shaders/iqm.wgsl`), on the same parameter structs
//! ([`crate::stack::SweepParams`], [`BandParams`], [`BatchParams`],
//! [`crate::align::warp::WarpParams`], [`WarpBand`]) and the same buffer
//! layout ([`super::layout`]). [`TwinStacker`] runs the whole GPU algorithm
//! (bands, halos, quads, batches, warped pushes) on the CPU; unit tests check
//! it against the CPU engine, so a layout bug shows up without a GPU.

// Index loops on purpose: they read like the WGSL beside them.
#![allow(clippy::needless_range_loop)]

use super::layout::*;
use crate::align::warp::Tables;
use crate::error::Result;
use crate::frame::{Frame, FrameView};
use crate::stack::{Cover, Neighbour, StackConfig, StackResult, SweepEngine};

mod finalize;
mod iqm;
mod measure;
mod select;
mod warp;

pub use finalize::finalize_invocation;
pub use iqm::iqm_invocation;
pub use measure::{measure_area_invocation, measure_point_invocation};
#[cfg(test)]
use select::load_iqm;
pub use select::select_invocation;
pub use warp::{warp_dispatch, warp_invocation};

/// The buffers of one band.
struct TwinBand {
    params: BandParams,
    frames: Vec<u32>,
    iqm: Vec<u32>,
    point: Vec<u32>,
    state: Vec<[u32; 4]>,
    out: Vec<[u32; 4]>,
    /// `select.wgsl`'s `cover`: per frame slot, the band's rows' spans.
    cover: Vec<[u32; 2]>,
}

/// The GPU algorithm run on the CPU through the twins: same plan, same
/// buffers, same dispatches.
pub struct TwinStacker {
    plan: Plan,
    swing_um: f32,
    bands: Vec<TwinBand>,
    batch: BatchParams,
}

impl TwinStacker {
    pub fn new(config: &StackConfig, limits: &PlanLimits) -> Result<Self> {
        config.validate()?;
        let plan = Plan::new(config, limits)?;
        let bands = plan
            .bands
            .iter()
            .map(|b| {
                let s = plan.sizes(b);
                TwinBand {
                    params: *b,
                    frames: vec![0; (s.frames / 4) as usize],
                    iqm: vec![0; (s.iqm / 4) as usize],
                    point: vec![0; (s.point / 4) as usize],
                    state: vec![[0; 4]; (s.state / 16) as usize],
                    out: vec![[0; 4]; (s.out / 16) as usize],
                    cover: vec![FULL_SPAN; BATCH * b.rows as usize],
                }
            })
            .collect();
        Ok(TwinStacker {
            plan,
            swing_um: config.swing_um,
            bands,
            batch: BatchParams::default(),
        })
    }

    fn run_batch(&mut self) {
        let p = self.plan.sweep;
        let narrow = self.plan.narrow;
        for b in &mut self.bands {
            let bp = b.params;
            for row in 0..bp.rows {
                for qx in 0..bp.stride / 4 {
                    select_invocation(
                        &p,
                        &bp,
                        narrow,
                        &self.batch,
                        &b.frames,
                        &b.iqm,
                        &mut b.state,
                        &b.cover,
                        qx,
                        row,
                    );
                }
            }
        }
        self.batch.count = 0;
    }
}

impl TwinStacker {
    /// The pushed frame's slot of each band filled by `fill`, then its focus
    /// measured and the batch advanced, as `GpuStacker`'s push does.
    fn push_with(
        &mut self,
        plane: u32,
        neighbour: Neighbour,
        cover: &Cover,
        mut fill: impl FnMut(&Plan, &BandParams, &mut [u32]),
    ) -> Result<()> {
        let slot = self.batch.count;
        let p = self.plan.sweep;
        for b in &mut self.bands {
            let bp = b.params;
            let rows = bp.rows as usize;
            b.cover[slot as usize * rows..(slot as usize + 1) * rows]
                .copy_from_slice(&band_cover(cover, &bp));
            let words = &mut b.frames
                [(slot * bp.slot_words) as usize..((slot + 1) * bp.slot_words) as usize];
            fill(&self.plan, &bp, words);
            let iqm =
                &mut b.iqm[(slot * bp.iqm_words) as usize..((slot + 1) * bp.iqm_words) as usize];
            if uses_point_pass(&p) {
                for t in 0..point_rows(&p, &bp) {
                    for x in 0..bp.stride {
                        measure_point_invocation(&p, &bp, words, &mut b.point, x, t);
                    }
                }
                for row in 0..bp.rows {
                    for qx in 0..bp.stride / 4 {
                        measure_area_invocation(&p, &bp, self.plan.narrow, &b.point, iqm, qx, row);
                    }
                }
                continue;
            }
            for seg in 0..bp.rows.div_ceil(bp.seg_rows) {
                for qx in 0..bp.stride / 4 {
                    iqm_invocation(&p, &bp, self.plan.narrow, words, iqm, qx, seg);
                }
            }
        }
        self.batch.frames[slot as usize] = PushParams {
            plane,
            inv_plane: 0xFFFF - plane,
            neighbour: neighbour as u32,
            slot,
        };
        self.batch.count += 1;
        if self.batch.count as usize == BATCH {
            self.run_batch();
        }
        Ok(())
    }
}

impl SweepEngine for TwinStacker {
    fn push_covered(
        &mut self,
        frame: FrameView<'_>,
        plane: u32,
        neighbour: Neighbour,
        cover: &Cover,
    ) -> Result<()> {
        self.push_with(plane, neighbour, cover, |plan, bp, words| {
            plan.pack_band(bp, frame, bytemuck::cast_slice_mut(words))
        })
    }

    /// `warp.wgsl`'s dispatch per band straight into the frame slot, as
    /// `GpuStacker` does.
    fn push_warped(
        &mut self,
        frame: FrameView<'_>,
        tables: &Tables,
        cover: &Cover,
        plane: u32,
        neighbour: Neighbour,
        _scratch: &mut Frame,
    ) -> Result<()> {
        let src: Vec<u32> = bytemuck::pod_collect_to_vec(&warp_source(frame));
        let coords = warp_coords(tables);
        self.push_with(plane, neighbour, cover, |plan, bp, words| {
            let band = plan.warp_band(bp);
            warp_dispatch(&tables.params, &band, &src, &coords, words)
        })
    }

    fn finish(&mut self, planes_pushed: u32) -> Result<StackResult> {
        if self.batch.count > 0 {
            self.run_batch();
        }
        let p = self.plan.sweep;
        let mut all = Vec::new();
        for b in &mut self.bands {
            let bp = b.params;
            for row in 0..bp.rows {
                for qx in 0..bp.stride / 4 {
                    finalize_invocation(&p, &bp, &b.state, &mut b.out, qx, row);
                }
            }
            all.extend_from_slice(bytemuck::cast_slice(&b.out));
            let reset = (RESET_FIELDS * bp.quads()) as usize;
            b.state[..reset].fill([0; 4]);
        }
        self.plan.unpack(&all, self.swing_um, planes_pushed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::focus::{measure_reference, FocusMeasure, FocusParams};
    use crate::frame::{Frame, PixelFormat};
    use crate::stack::cpu::CpuStacker;

    fn limits(max_binding: u64, seg_rows: u32) -> PlanLimits {
        PlanLimits {
            max_binding,
            max_buffer: u64::MAX,
            offset_align: 16,
            max_workgroups: 65535,
            seg_rows,
        }
    }

    fn frames(w: u32, h: u32, format: PixelFormat, n: usize, seed: u64) -> Vec<Frame> {
        let mut rng = crate::sim::rng::Rng::new(seed);
        let mut next = move || (rng.next_u64() >> 32) as u32;
        let len = (w * h) as usize * format.channels();
        (0..n)
            .map(|_| {
                // Few levels, so that ties are common.
                let v: Vec<u32> = (0..len).map(|_| next() % 4 * 60).collect();
                match format {
                    PixelFormat::Gray8 => Frame::gray8(w, h, v.iter().map(|&x| x as u8).collect()),
                    PixelFormat::Rgb8 => Frame::rgb8(w, h, v.iter().map(|&x| x as u8).collect()),
                    PixelFormat::Gray16 => {
                        Frame::gray16(w, h, v.iter().map(|&x| (x * 271) as u16).collect())
                    }
                }
                .unwrap()
            })
            .collect()
    }

    fn run(engine: &mut dyn SweepEngine, frames: &[Frame], order: &[usize]) -> StackResult {
        let mut last: Option<usize> = None;
        for &k in order {
            let nb = match last {
                Some(l) if l + 1 == k => Neighbour::Below,
                Some(l) if l == k + 1 => Neighbour::Above,
                _ => Neighbour::None,
            };
            engine.push(frames[k].view(), k as u32, nb).unwrap();
            last = Some(k);
        }
        engine.finish(order.len() as u32).unwrap()
    }

    #[test]
    fn twin_matches_cpu_engine() {
        let cases = [
            (1, 1, PixelFormat::Gray8, 1, 2, 3, u64::MAX, 64),
            (7, 5, PixelFormat::Gray8, 1, 2, 5, u64::MAX, 2),
            (13, 11, PixelFormat::Rgb8, 2, 1, 10, u64::MAX, 3),
            (9, 17, PixelFormat::Gray16, 1, 0, 9, 4096, 4),
            (21, 19, PixelFormat::Gray8, 2, 4, 12, 3000, 5),
            (6, 30, PixelFormat::Rgb8, 1, 3, 17, 2600, 7),
            (3, 8, PixelFormat::Gray16, 3, 2, 4, u64::MAX, 1),
        ];
        let runs = cases
            .iter()
            .flat_map(|c| FocusMeasure::ALL.map(|m| (*c, m)))
            .enumerate();
        for (i, ((w, h, format, r, a, n, max_binding, seg), measure)) in runs {
            let focus = FocusParams {
                dispersion_radius: r,
                area_radius: a,
            };
            let config = StackConfig::new(w, h, format, n)
                .with_focus(focus)
                .with_measure(measure);
            if config.validate().is_err() {
                continue;
            }
            let fr = frames(w, h, format, n, i as u64 + 1);
            let up: Vec<usize> = (0..n).collect();
            let down: Vec<usize> = (0..n).rev().collect();
            let shuffled: Vec<usize> = (0..n).map(|k| (k * 7 + 3) % n).collect();
            let lim = limits(max_binding, seg);
            let mut twin = TwinStacker::new(&config, &lim).unwrap();
            let partial: Vec<usize> = (0..n).filter(|k| k % 3 != 1).collect();
            for order in [&up, &partial, &down, &partial, &shuffled] {
                let want = run(&mut CpuStacker::new(&config), &fr, order);
                let got = run(&mut twin, &fr, order);
                crate::stack::assert_same(&got, &want, &format!("case {i} order {order:?}"));
            }
        }
    }

    /// The two `measure.wgsl` passes, band by band, equal
    /// [`measure_reference`] at every pixel, narrow and wide slots, with and
    /// without bands.
    #[test]
    fn measure_twin_matches_reference() {
        let measures = [
            FocusMeasure::Mlap,
            FocusMeasure::Tenengrad,
            FocusMeasure::Variance,
        ];
        let cases = [
            (1, 1, PixelFormat::Gray8, 1, 2, u64::MAX),
            (7, 5, PixelFormat::Gray8, 1, 0, u64::MAX),
            (13, 11, PixelFormat::Rgb8, 2, 1, u64::MAX),
            (9, 17, PixelFormat::Gray16, 1, 0, 2048),
            (21, 19, PixelFormat::Gray8, 3, 4, 6000),
            (6, 30, PixelFormat::Rgb8, 1, 3, 2600),
            (10, 23, PixelFormat::Gray16, 2, 2, 3000),
        ];
        let mut checked = 0;
        for (i, &(w, h, format, r, a, max_binding)) in cases.iter().enumerate() {
            for measure in measures {
                let focus = FocusParams {
                    dispersion_radius: r,
                    area_radius: a,
                };
                let config = StackConfig::new(w, h, format, 1)
                    .with_focus(focus)
                    .with_measure(measure);
                if config.validate().is_err() {
                    continue;
                }
                let frame = &frames(w, h, format, 1, i as u64 + 7)[0];
                let plan = Plan::new(&config, &limits(max_binding, 4)).unwrap();
                if max_binding != u64::MAX {
                    assert!(plan.bands.len() > 1, "case {i}: one band");
                }
                let p = plan.sweep;
                let mut got = vec![0u32; (w * h) as usize];
                for bp in &plan.bands {
                    let s = plan.sizes(bp);
                    let mut words = vec![0u32; bp.slot_words as usize];
                    plan.pack_band(bp, frame.view(), bytemuck::cast_slice_mut(&mut words));
                    let mut point = vec![0u32; (s.point / 4) as usize];
                    let mut focus = vec![0u32; bp.iqm_words as usize];
                    for t in 0..point_rows(&p, bp) {
                        for x in 0..bp.stride {
                            measure_point_invocation(&p, bp, &words, &mut point, x, t);
                        }
                    }
                    for row in 0..bp.rows {
                        for qx in 0..bp.stride / 4 {
                            measure_area_invocation(
                                &p,
                                bp,
                                plan.narrow,
                                &point,
                                &mut focus,
                                qx,
                                row,
                            );
                        }
                    }
                    for row in 0..bp.rows {
                        for x in 0..w {
                            let q = row * bp.stride / 4 + x / 4;
                            let v = load_iqm(bp, plan.narrow, &focus, 0, q)[(x % 4) as usize];
                            got[((bp.y0 + row) * w + x) as usize] = v;
                        }
                    }
                }
                for y in 0..h {
                    for x in 0..w {
                        let want = measure_reference(&frame.view(), measure, &focus, x, y);
                        assert_eq!(
                            got[(y * w + x) as usize],
                            want,
                            "case {i} {measure:?} at ({x}, {y})"
                        );
                    }
                }
                checked += 1;
            }
        }
        assert!(checked >= 15, "{checked} cases checked");
    }

    /// Warped pushes, `warp.wgsl`'s dispatch per band into the frame slot,
    /// equal the CPU engine fed the CPU warp's frames with the same cover,
    /// banded or not.
    #[test]
    fn twin_warped_pushes_equal_cpu_warped_frames() {
        use crate::align::warp::{warp, Tables, WarpParams};
        use crate::align::Transform;
        let cases = [
            (17, 13, PixelFormat::Gray8, FocusMeasure::Iqm, u64::MAX),
            (6, 30, PixelFormat::Rgb8, FocusMeasure::Tenengrad, 2600),
            (10, 23, PixelFormat::Gray16, FocusMeasure::Iqm, 3000),
        ];
        for (i, &(w, h, format, measure, max_binding)) in cases.iter().enumerate() {
            let n = 5;
            let config = StackConfig::new(w, h, format, n)
                .with_focus(FocusParams {
                    dispersion_radius: 1,
                    area_radius: 2,
                })
                .with_measure(measure);
            let (sw, sh) = (w + 3, h - 2);
            let fr = frames(sw, sh, format, n, i as u64 + 3);
            let lim = limits(max_binding, 4);
            let plan = Plan::new(&config, &lim).unwrap();
            if max_binding != u64::MAX {
                assert!(plan.bands.len() > 1, "case {i}: one band");
            }
            let mut twin = TwinStacker::new(&config, &lim).unwrap();
            let mut cpu = CpuStacker::new(&config);
            let mut scratch = Frame::zeros(1, 1, format).unwrap();
            for (k, f) in fr.iter().enumerate() {
                let m = Transform::similarity(
                    1.0 + 0.01 * k as f64,
                    (k as f64 * 0.7).to_radians(),
                    0.37 * k as f64 - 1.0,
                    -0.61 * k as f64,
                );
                let params = WarpParams {
                    width: w,
                    height: h,
                    src_width: sw,
                    src_height: sh,
                };
                let t = Tables::new(&m, params).unwrap();
                let nb = if k == 0 {
                    Neighbour::None
                } else {
                    Neighbour::Below
                };
                // Odd planes with their cover (margins 0 and 1), even ones
                // without.
                let mut cover = Vec::new();
                if k % 2 == 1 {
                    t.coverage(k as u32 / 2, &mut cover);
                }
                twin.push_warped(f.view(), &t, &cover, k as u32, nb, &mut scratch)
                    .unwrap();
                let warped = warp(f, &m, w, h).unwrap();
                cpu.push_covered(warped.view(), k as u32, nb, &cover)
                    .unwrap();
            }
            let want = cpu.finish(n as u32).unwrap();
            let got = twin.finish(n as u32).unwrap();
            crate::stack::assert_same(&got, &want, &format!("case {i}"));
        }
    }

    #[test]
    fn halo_covers_every_measure() {
        for measure in FocusMeasure::ALL {
            for (r, a) in [(1, 0), (1, 2), (3, 1), (8, 16)] {
                let focus = FocusParams {
                    dispersion_radius: r,
                    area_radius: a,
                };
                let p = StackConfig::new(9, 9, PixelFormat::Gray8, 2)
                    .with_focus(focus)
                    .with_measure(measure)
                    .sweep_params();
                assert!(halo(&p) >= r.max(1) + a);
            }
        }
    }

    #[test]
    fn tiny_bindings_make_several_bands() {
        // The paper's 5×5 window: the limits below are sized for its halo.
        let config = StackConfig::new(21, 40, PixelFormat::Gray8, 3).with_focus(FocusParams::PAPER);
        let plan = Plan::new(&config, &limits(3000, 8)).unwrap();
        assert!(plan.bands.len() > 2, "{} bands", plan.bands.len());
        let rows: u32 = plan.bands.iter().map(|b| b.rows).sum();
        assert_eq!(rows, 40);
        assert!(matches!(
            Plan::new(&config, &limits(64, 8)),
            Err(crate::error::Error::DeviceLimit { .. })
        ));
    }
}
