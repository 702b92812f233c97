//! Motion-gated estimates of the finger tips: the controller's own knowledge
//! (the moves it commanded) predicts where each tip is in the next sweep,
//! and a measurement far from its prediction is not believed.
//!
//! Why: beside a sphere, LTPM's tip slides along the finger's axis. The
//! sphere's rim, nearly parallel to a finger's inner lines where the glass
//! touches it, lengthens a line (the tip jumps 12–15 µm up the rim, on
//! alternate sweeps) or cuts it short (the tip of a finger pressed on the
//! sphere reads 8–10 µm down its axis). Either error moves the tips'
//! midpoint by several µm, so the approach jerks back and forth and the gap
//! after the close reads µm off the truth (`grasp-failed` aborts). The
//! errors lie along the axis, and the lines' extension is still the axis.
//!
//! The rules, per finger and sweep ([`TipGate`]):
//!
//! 1. Prediction: the last estimate moved by the commanded stage move (both
//!    fingers) and fine-module move (the right finger). The right finger's
//!    prediction rides on the left's measurement of the same sweep (their
//!    offset changes only by fine-module moves), and its gap to the left
//!    tip is at least the sphere's diameter while a sphere lies between the
//!    tips (a rigid sphere stops the glass).
//! 2. Only near a sphere (the tip within its radius + `near_um` of the
//!    sphere's centre) is a measurement gated; elsewhere it is taken as it
//!    comes. Near one, a measurement within `gate_um` of the prediction (x
//!    and y) is taken.
//! 3. Otherwise the tip is re-read on the predicted row
//!    ([`crate::locate::ltpm::tip_at_row`]): x from the inner lines at that
//!    row, z from the inclined-line fit there; taken if its x is within the
//!    gate (wider for the right finger by the fine-module x motion of the
//!    last two commands, which a sphere may have stopped).
//! 4. Otherwise nothing is taken this sweep: the prediction is reported for
//!    up to `coast` sweeps (the motion is known), then the tip is reported
//!    missing (the controller holds, and aborts after its own limit).
//!    Measurements that keep disagreeing with the prediction but agree with
//!    each other for `reacquire` sweeps are taken (the hand moved otherwise
//!    than commanded, e.g. it was blocked).
//!
//! 5. Glass does not overlap a rigid sphere: where the sweep shows a sphere
//!    between the tips and level with one, that tip's x is kept outside the
//!    sphere's outline (within `contact_tol_um`). A sphere stuck on a
//!    finger's inner face otherwise pulls that tip 6 µm into it, and a
//!    push-off that closes to D + 1 µm on such a gap never touches.
//!
//! Before the first measurement there is no prediction and everything is
//! taken. z is in the world frame (the sweep's z0 added), so an adaptive
//! SWING does not move the estimates.

use super::Command;

/// Options of [`TipGate`].
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct GateParams {
    /// Largest difference in x and in y between a measured tip and its
    /// prediction, µm (the tips' noise is ≈ 0.5 µm, a move's error 1–2 % +
    /// 0.2 µm; a rim-lengthened tip is 8–15 µm off).
    pub gate_um: f64,
    /// Sweeps in a row a tip is reported from its prediction alone.
    pub coast: u32,
    /// Rejected measurements in a row, agreeing with each other within the
    /// gate, after which they are taken.
    pub reacquire: u32,
    /// The gate applies to a tip within the sphere's radius plus this of the
    /// sphere's centre (in x, y), µm; farther out LTPM's tip is taken as
    /// it comes (and a missing one is still predicted for `coast` sweeps).
    pub near_um: f64,
    /// How far a tip may be read inside a sphere that lies between the
    /// tips before it is put back on the sphere's outline, µm.
    pub contact_tol_um: f64,
}

impl Default for GateParams {
    fn default() -> Self {
        GateParams {
            gate_um: 3.0,
            coast: 2,
            reacquire: 4,
            near_um: 12.0,
            contact_tol_um: 1.0,
        }
    }
}

/// What a tip's measurement became.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Taken {
    /// LTPM's tip, near its prediction (or the first one).
    Measured,
    /// Re-read on the predicted row.
    Row,
    /// Rejected measurements that agreed with each other.
    Reacquired,
    /// The prediction alone (coasting).
    Predicted,
    /// Nothing reported.
    Lost,
}

#[derive(Debug, Clone, Default)]
struct Track {
    est: Option<[f64; 3]>,
    misses: u32,
    pending: Option<[f64; 3]>,
    pending_n: u32,
}

impl Track {
    fn shift(&mut self, d: [f64; 3]) {
        for p in [&mut self.est, &mut self.pending].into_iter().flatten() {
            for i in 0..3 {
                p[i] += d[i];
            }
        }
    }

    fn take(&mut self, v: [f64; 3]) -> [f64; 3] {
        self.est = Some(v);
        self.misses = 0;
        self.pending = None;
        self.pending_n = 0;
        v
    }
}

/// One tip's estimate (world µm; `None`: missing) and how it was taken.
pub type TipEstimate = (Option<[f64; 3]>, Taken);

/// A sphere the gate knows of (world coordinates), for the contact rule.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SphereHint {
    pub center_um: [f64; 3],
    pub diameter_um: f64,
}

/// Gates the two tips' measurements on the commanded motion (module docs).
#[derive(Debug, Clone, Default)]
pub struct TipGate {
    pub params: GateParams,
    left: Track,
    right: Track,
    /// |fine-module x| of the last two commands, µm.
    finger_x: [f64; 2],
    sphere: Option<SphereHint>,
    last_sphere: Option<SphereHint>,
}

/// One finger's evidence for [`TipGate::update`]: its LTPM tip, if any, and
/// a function that re-reads the tip on a given row (y, µm).
pub struct Evidence<'a> {
    pub raw: Option<[f64; 3]>,
    pub at_row: &'a dyn Fn(f64) -> Option<[f64; 3]>,
}

fn dist_xy(a: [f64; 3], b: [f64; 3]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

impl TipGate {
    pub fn new(params: GateParams) -> Self {
        TipGate {
            params,
            ..TipGate::default()
        }
    }

    /// Moves the predictions by a command the hand was given.
    pub fn commanded(&mut self, cmd: &Command) {
        let (stage, finger) = match cmd {
            Command::Move {
                stage_um,
                finger_um,
            } => (*stage_um, *finger_um),
            _ => ([0.0; 3], [0.0; 3]),
        };
        self.left.shift(stage);
        self.right.shift([
            stage[0] + finger[0],
            stage[1] + finger[1],
            stage[2] + finger[2],
        ]);
        self.finger_x = [finger[0].abs(), self.finger_x[0]];
    }

    /// The sphere of this sweep, if one was found (world coordinates).
    pub fn see_sphere(&mut self, s: Option<SphereHint>) {
        self.last_sphere = s.or(self.last_sphere);
        self.sphere = s;
    }

    /// The sphere the gate saw last.
    pub fn last_sphere(&self) -> Option<SphereHint> {
        self.last_sphere
    }

    /// This sweep's tips (world coordinates) from the fingers' evidence, and
    /// how each was taken.
    pub fn update(&mut self, left: Evidence, right: Evidence) -> (TipEstimate, TipEstimate) {
        let g = self.params.gate_um;
        let near = |p: Option<[f64; 3]>| match (p, self.sphere) {
            (Some(p), Some(s)) => {
                dist_xy(p, s.center_um) < s.diameter_um / 2.0 + self.params.near_um
            }
            _ => false,
        };
        let left_pred = self.left.est;
        let near_left = near(left_pred.or(left.raw));
        let l = Self::one(&mut self.left, &self.params, left_pred, left, g, near_left);
        // The right finger rides on the left's fresh measurement.
        let mut right_pred = self.right.est;
        if let (Some(rp), Some(lp), (Some(lv), Taken::Measured | Taken::Row)) =
            (right_pred.as_mut(), left_pred, l)
        {
            for i in 0..3 {
                rp[i] += lv[i] - lp[i];
            }
        }
        // A sphere between the tips stops the glass at gap = D.
        if let (Some(rp), Some(lv), Some(s)) = (right_pred.as_mut(), l.0, self.sphere) {
            let r = s.diameter_um / 2.0;
            let c = s.center_um;
            let mid_y = (lv[1] + rp[1]) / 2.0;
            let mid_z = (lv[2] + rp[2]) / 2.0;
            let between = c[0] > lv[0]
                && c[0] < lv[0] + s.diameter_um + g
                && (c[1] - mid_y).abs() <= 0.75 * r
                && (c[2] - mid_z).abs() <= 0.9 * r;
            if between {
                rp[0] = rp[0].max(lv[0] + s.diameter_um);
            }
        }
        let gx = g + self.finger_x[0] + self.finger_x[1];
        let near_right = near(right_pred.or(right.raw));
        let mut r = Self::one(
            &mut self.right,
            &self.params,
            right_pred,
            right,
            gx,
            near_right,
        );
        let mut l = l;
        // Glass does not overlap a rigid sphere: a tip read into the sphere
        // between the tips (its rim lengthening the finger's inner line) is
        // put back on the sphere's side.
        if let (Some(lv), Some(rv), Some(s)) = (l.0.as_mut(), r.0.as_mut(), self.sphere) {
            let rad = s.diameter_um / 2.0;
            let c = s.center_um;
            let level = |t: &[f64; 3]| {
                (c[1] - t[1]).abs() <= 0.75 * rad && (c[2] - t[2]).abs() <= 0.9 * rad
            };
            if c[0] > lv[0] && c[0] < rv[0] {
                let tol = self.params.contact_tol_um;
                if level(lv) {
                    lv[0] = lv[0].min(c[0] - rad + tol);
                }
                if level(rv) {
                    rv[0] = rv[0].max(c[0] + rad - tol);
                }
                self.left.est = Some(*lv);
                self.right.est = Some(*rv);
            }
        }
        (l, r)
    }

    fn one(
        t: &mut Track,
        p: &GateParams,
        pred: Option<[f64; 3]>,
        ev: Evidence,
        gate_x: f64,
        near: bool,
    ) -> TipEstimate {
        let g = p.gate_um;
        // Away from spheres LTPM's tip is what it reads (and re-anchors a
        // prediction the moves' errors have drifted).
        let pred = pred.filter(|_| near || ev.raw.is_none());
        let Some(pred) = pred else {
            return match ev.raw {
                Some(v) => (Some(t.take(v)), Taken::Measured),
                None => (None, Taken::Lost),
            };
        };
        let near = |v: [f64; 3]| (v[0] - pred[0]).abs() <= gate_x && (v[1] - pred[1]).abs() <= g;
        if let Some(v) = ev.raw.filter(|&v| near(v)) {
            return (Some(t.take(v)), Taken::Measured);
        }
        if ev.raw.is_some() {
            if let Some(v) = (ev.at_row)(pred[1]).filter(|&v| near(v)) {
                return (Some(t.take(v)), Taken::Row);
            }
        }
        if let Some(v) = ev.raw {
            match t.pending {
                Some(q) if dist_xy(q, v) <= g => t.pending_n += 1,
                _ => t.pending_n = 1,
            }
            t.pending = Some(v);
            if t.pending_n >= p.reacquire.max(1) {
                return (Some(t.take(v)), Taken::Reacquired);
            }
        }
        t.est = Some(pred);
        t.misses += 1;
        if t.misses <= p.coast {
            (Some(pred), Taken::Predicted)
        } else {
            (None, Taken::Lost)
        }
    }
}
