//! Real-time tracking of the micro hand over successive sweeps (paper B
//! §5.1): LTPM on every AIF/HEIGHT pair, searched only in a window predicted
//! from the last tips (their bounding box, moved by the last velocity, grown
//! by a margin, and extended down the fingers far enough for the lines and
//! the HEIGHT fit). After a miss the next sweep searches the whole image.

use std::time::Instant;

use super::ltpm::{self, LtpmParams, LtpmReport};
use super::{Geometry, Tip};
use crate::stack::StackResult;
use crate::vision::Rect;

/// Options of the tracker.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrackParams {
    pub ltpm: LtpmParams,
    /// Room around the predicted tips, pixels.
    pub margin_px: f64,
    /// How far below the tips the window reaches, pixels (at least the HEIGHT
    /// fit's length plus the shortest line).
    pub below_px: f64,
}

impl Default for TrackParams {
    fn default() -> Self {
        TrackParams {
            ltpm: LtpmParams::default(),
            margin_px: 40.0,
            below_px: 200.0,
        }
    }
}

/// One sweep's tracking result.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct TrackStep {
    /// Both fingers found.
    pub found: bool,
    pub tips: Vec<Tip>,
    /// The window searched (`None`: the whole image).
    pub window: Option<Rect>,
    /// Time of the search (LTPM in the window), ms.
    pub search_ms: f64,
    /// Lines of each finger found (left, right), 0 where none matched.
    pub lines_per_finger: Vec<usize>,
    /// Fingers whose group held exactly three lines.
    pub three_line_fingers: usize,
    /// Of those, the ones whose pattern matched a row of Table 2.
    pub three_line_table2: usize,
    /// The reason when not found.
    pub error: Option<String>,
}

/// Tracks the two fingers from sweep to sweep.
#[derive(Debug, Clone)]
pub struct Tracker {
    pub params: TrackParams,
    last: Option<Vec<Tip>>,
    velocity_px: [f64; 2],
}

impl Tracker {
    pub fn new(params: TrackParams) -> Self {
        Tracker {
            params,
            last: None,
            velocity_px: [0.0; 2],
        }
    }

    /// The window the next search will use.
    pub fn predicted_window(&self, width: u32, height: u32) -> Option<Rect> {
        let last = self.last.as_ref()?;
        let (v, m) = (self.velocity_px, self.params.margin_px);
        let xs = last.iter().map(|t| t.tip_px[0] + v[0]);
        let ys = last.iter().map(|t| t.tip_px[1] + v[1]);
        let x0 = xs.clone().fold(f64::INFINITY, f64::min) - m;
        let x1 = xs.fold(f64::NEG_INFINITY, f64::max) + m;
        let y0 = ys.clone().fold(f64::INFINITY, f64::min) - m;
        let y1 = ys.fold(f64::NEG_INFINITY, f64::max) + self.params.below_px;
        let (x0, y0) = (x0.max(0.0) as u32, y0.max(0.0) as u32);
        let (x1, y1) = (x1.max(0.0) as u32, y1.max(0.0) as u32);
        Some(
            Rect::new(x0, y0, x1.saturating_sub(x0) + 1, y1.saturating_sub(y0) + 1)
                .clip(width, height),
        )
    }

    /// Tracks one sweep.
    pub fn step(&mut self, result: &StackResult, geom: &Geometry) -> TrackStep {
        let window = self.predicted_window(result.width, result.height);
        let params = LtpmParams {
            window,
            ..self.params.ltpm.clone()
        };
        let start = Instant::now();
        let report = ltpm::analyse(result, geom, &params);
        let search_ms = start.elapsed().as_secs_f64() * 1e3;
        let (report, error) = match report {
            Ok(r) => (r, None),
            Err(e) => (
                LtpmReport {
                    fingers: Vec::new(),
                    lines: Vec::new(),
                },
                Some(e.to_string()),
            ),
        };
        let found = report.fingers.len() == 2;
        let three: Vec<_> = report
            .fingers
            .iter()
            .filter(|f| f.lines.len() == 3)
            .collect();
        let tips: Vec<Tip> = report.fingers.iter().map(|f| f.tip.clone()).collect();
        if found {
            if let Some(last) = &self.last {
                let d = |i: usize| tips[0].tip_px[i] - last[0].tip_px[i];
                self.velocity_px = [d(0), d(1)];
            }
            self.last = Some(tips.clone());
        } else {
            self.last = None;
            self.velocity_px = [0.0; 2];
        }
        TrackStep {
            found,
            lines_per_finger: report.fingers.iter().map(|f| f.matched.count).collect(),
            three_line_fingers: three.len(),
            three_line_table2: three.iter().filter(|f| f.matched.count == 3).count(),
            tips,
            window,
            search_ms,
            error: if found {
                None
            } else {
                error.or_else(|| Some("only one finger matched".into()))
            },
        }
    }
}
