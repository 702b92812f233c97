//! Connected-component labelling with region statistics (area, bounding
//! box, centroid, extreme points). The labels are imageproc's; the
//! statistics, which it lacks, are one pass over the labels here.

use super::GrayImage;

/// Which neighbours join two foreground pixels into one component.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, Default, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum Connectivity {
    /// Edge neighbours only.
    Four,
    /// Edge and corner neighbours.
    #[default]
    Eight,
}

/// One connected component and its statistics. Points are (column, row).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Region {
    /// Its label in [`Components::labels`], 1-based.
    pub label: u32,
    /// Pixels.
    pub area: u64,
    /// Inclusive bounding box `[x0, y0, x1, y1]`.
    pub bbox: [u32; 4],
    /// Mean of its pixel positions.
    pub centroid: [f64; 2],
    /// A pixel of smallest column; of those, the one whose row is nearest the
    /// centroid's (ties: the smaller row). Likewise below.
    pub leftmost: [u32; 2],
    /// A pixel of largest column, row nearest the centroid's.
    pub rightmost: [u32; 2],
    /// A pixel of smallest row, column nearest the centroid's (ties: the
    /// smaller column).
    pub topmost: [u32; 2],
    /// A pixel of largest row, column nearest the centroid's.
    pub bottommost: [u32; 2],
}

impl Region {
    /// `true` when the region reaches the border of a `width`×`height` image.
    pub fn touches_border(&self, width: u32, height: u32) -> bool {
        self.bbox[0] == 0
            || self.bbox[1] == 0
            || self.bbox[2] + 1 >= width
            || self.bbox[3] + 1 >= height
    }
}

/// The labels of every pixel and the statistics of each component.
#[derive(Debug, Clone, PartialEq)]
pub struct Components {
    /// Row-major, `width·height` labels; 0 is background, components are
    /// numbered 1.. in the raster order of their first pixel.
    pub labels: Vec<u32>,
    pub width: u32,
    pub height: u32,
    /// One per label, sorted by label (`regions[i].label == i + 1`).
    pub regions: Vec<Region>,
}

impl Components {
    /// The label at (x, y); 0 outside the image.
    pub fn label_at(&self, x: u32, y: u32) -> u32 {
        if x < self.width && y < self.height {
            self.labels[y as usize * self.width as usize + x as usize]
        } else {
            0
        }
    }

    /// The region with the largest area (the first of equals), if any.
    pub fn largest(&self) -> Option<&Region> {
        self.regions
            .iter()
            .fold(None, |best: Option<&Region>, r| match best {
                Some(b) if b.area >= r.area => Some(b),
                _ => Some(r),
            })
    }
}

/// Labels the connected components of the non-zero pixels of `binary`
/// (every non-zero value is foreground, whatever its level) and measures
/// them. An empty image gives no region.
pub fn label_components(binary: &GrayImage, connectivity: Connectivity) -> Components {
    let (w, h) = binary.dimensions();
    if w == 0 || h == 0 {
        return Components {
            labels: Vec::new(),
            width: w,
            height: h,
            regions: Vec::new(),
        };
    }
    // imageproc joins only equal neighbours: make every foreground pixel 1.
    let mut fg = binary.clone();
    fg.iter_mut().for_each(|p| *p = (*p != 0) as u8);
    let conn = match connectivity {
        Connectivity::Four => imageproc::region_labelling::Connectivity::Four,
        Connectivity::Eight => imageproc::region_labelling::Connectivity::Eight,
    };
    let labels =
        imageproc::region_labelling::connected_components(&fg, conn, image::Luma([0u8])).into_raw();
    let regions = region_stats(&labels, w, h);
    Components {
        labels,
        width: w,
        height: h,
        regions,
    }
}

/// Statistics of labels 1..=max in a row-major label image.
pub(crate) fn region_stats(labels: &[u32], w: u32, h: u32) -> Vec<Region> {
    let n = labels.iter().copied().max().unwrap_or(0) as usize;
    let mut acc = vec![(0u64, [u32::MAX, u32::MAX, 0u32, 0u32], 0u64, 0u64); n];
    for y in 0..h {
        let row = &labels[y as usize * w as usize..][..w as usize];
        for (x, &l) in row.iter().enumerate() {
            if l == 0 {
                continue;
            }
            let a = &mut acc[l as usize - 1];
            let x = x as u32;
            a.0 += 1;
            a.1[0] = a.1[0].min(x);
            a.1[1] = a.1[1].min(y);
            a.1[2] = a.1[2].max(x);
            a.1[3] = a.1[3].max(y);
            a.2 += x as u64;
            a.3 += y as u64;
        }
    }
    let at = |x: u32, y: u32| labels[y as usize * w as usize + x as usize];
    // The pixel of `label` on a bbox side nearest `target` along that side.
    let nearest = |label: u32, pts: &mut dyn Iterator<Item = (u32, u32)>, target: f64, by_x| {
        let mut best: Option<((u32, u32), f64)> = None;
        for (x, y) in pts {
            if at(x, y) != label {
                continue;
            }
            let d = ((if by_x { x } else { y }) as f64 - target).abs();
            if best.is_none_or(|(_, bd)| d < bd) {
                best = Some(((x, y), d));
            }
        }
        best.map(|(p, _)| [p.0, p.1]).unwrap_or([0, 0])
    };
    acc.iter()
        .enumerate()
        .map(|(i, &(area, b, sx, sy))| {
            let label = i as u32 + 1;
            let c = [sx as f64 / area as f64, sy as f64 / area as f64];
            Region {
                label,
                area,
                bbox: b,
                centroid: c,
                leftmost: nearest(label, &mut (b[1]..=b[3]).map(|y| (b[0], y)), c[1], false),
                rightmost: nearest(label, &mut (b[1]..=b[3]).map(|y| (b[2], y)), c[1], false),
                topmost: nearest(label, &mut (b[0]..=b[2]).map(|x| (x, b[1])), c[0], true),
                bottommost: nearest(label, &mut (b[0]..=b[2]).map(|x| (x, b[3])), c[0], true),
            }
        })
        .collect()
}
