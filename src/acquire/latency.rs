//! Bounded latency under overload: the bound ([`MaxLatency`]), the clock the
//! pipeline reads, and the estimate the worker sheds sweeps by.
//!
//! A result's latency is [`super::SweepResult::latency`]: from `push` of the
//! sweep's last frame to the result ready. When the worker takes a frame of a
//! sweep it predicts that latency from how long the frame waited in the ring
//! (its lag), the measured cost of a frame and of a finish, the camera's
//! frame interval and the frames still to come; a sweep predicted late is
//! shed (its queued frames freed, the rest dropped at `push`), preferably at
//! its first frame, before any work is spent on it.

use std::fmt;
use std::sync::atomic::{AtomicU64, Ordering::Relaxed};
use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::error::{Error, Result};

/// How late a result may be ([`super::AcquireConfig::max_latency`]). Under
/// [`super::BackPressure::Block`] no bound applies: the camera stalls instead.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum MaxLatency {
    /// Two sweep periods (default), the period measured from the push times
    /// of successive sweeps' first frames; no bound until two sweeps have
    /// started.
    #[default]
    TwoSweeps,
    /// At most this long (more than zero).
    Within(Duration),
    /// No bound: results come however late.
    Unbounded,
}

impl MaxLatency {
    /// `ms` milliseconds, or [`MaxLatency::Unbounded`] for 0 (the convention
    /// of `allfocus live --max-latency-ms` and the C ABI).
    pub fn from_ms(ms: f64) -> Result<Self> {
        if !(ms.is_finite() && (0.0..=86_400_000.0).contains(&ms)) {
            return Err(Error::InvalidParameter(format!(
                "max latency {ms} ms is outside [0, 86400000] (0: no bound)"
            )));
        }
        Ok(if ms == 0.0 {
            MaxLatency::Unbounded
        } else {
            MaxLatency::Within(Duration::from_secs_f64(ms / 1e3))
        })
    }

    pub(crate) fn validate(&self) -> Result<()> {
        match self {
            MaxLatency::Within(d) if d.is_zero() => Err(Error::InvalidParameter(
                "max latency must be more than zero (MaxLatency::Unbounded for no bound)".into(),
            )),
            _ => Ok(()),
        }
    }

    /// The bound for a measured sweep period, if one applies.
    pub(crate) fn bound(&self, period: Option<Duration>) -> Option<Duration> {
        match *self {
            MaxLatency::TwoSweeps => period.map(|p| 2 * p),
            MaxLatency::Within(d) => Some(d),
            MaxLatency::Unbounded => None,
        }
    }
}

const TWO_SWEEPS: u64 = u64::MAX;
const UNBOUNDED: u64 = u64::MAX - 1;

/// A [`MaxLatency`] that `Pipeline::set_max_latency` can change while the
/// worker reads it.
#[derive(Debug)]
pub(crate) struct SharedBound(AtomicU64);

impl SharedBound {
    pub fn new(m: MaxLatency) -> Self {
        let b = SharedBound(AtomicU64::new(0));
        b.set(m);
        b
    }

    pub fn set(&self, m: MaxLatency) {
        let code = match m {
            MaxLatency::TwoSweeps => TWO_SWEEPS,
            MaxLatency::Unbounded => UNBOUNDED,
            MaxLatency::Within(d) => (d.as_nanos().min(UNBOUNDED as u128 - 1) as u64).max(1),
        };
        self.0.store(code, Relaxed);
    }

    pub fn get(&self) -> MaxLatency {
        match self.0.load(Relaxed) {
            TWO_SWEEPS => MaxLatency::TwoSweeps,
            UNBOUNDED => MaxLatency::Unbounded,
            ns => MaxLatency::Within(Duration::from_nanos(ns)),
        }
    }
}

/// The time source of a pipeline (`push` times, result times, the costs the
/// worker measures): the system's monotonic clock unless a test injects a
/// fake one.
#[derive(Clone)]
pub struct Clock(Arc<dyn Fn() -> Instant + Send + Sync>);

impl Clock {
    pub fn new(now: impl Fn() -> Instant + Send + Sync + 'static) -> Self {
        Clock(Arc::new(now))
    }

    pub fn now(&self) -> Instant {
        (self.0)()
    }
}

impl Default for Clock {
    fn default() -> Self {
        Clock::new(Instant::now)
    }
}

impl fmt::Debug for Clock {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("Clock")
    }
}

impl PartialEq for Clock {
    fn eq(&self, other: &Self) -> bool {
        Arc::ptr_eq(&self.0, &other.0)
    }
}

/// A piece of the worker's work, for [`WorkHook`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Work {
    /// A frame was fed to the stacker.
    Frame,
    /// The stacker was finished (a result, or the reset of a shed sweep).
    Finish,
}

/// Called on the worker after each piece of work (tests: a deliberately slow
/// stacker advances a fake [`Clock`] here).
#[derive(Clone)]
pub struct WorkHook(Arc<dyn Fn(Work) + Send + Sync>);

impl WorkHook {
    pub fn new(f: impl Fn(Work) + Send + Sync + 'static) -> Self {
        WorkHook(Arc::new(f))
    }

    pub fn call(&self, w: Work) {
        (self.0)(w)
    }
}

impl fmt::Debug for WorkHook {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("WorkHook")
    }
}

impl PartialEq for WorkHook {
    fn eq(&self, other: &Self) -> bool {
        Arc::ptr_eq(&self.0, &other.0)
    }
}

/// An exponentially weighted mean of durations, in seconds.
#[derive(Debug, Clone, Copy)]
struct Ewma {
    weight: f64,
    mean: Option<f64>,
}

impl Ewma {
    const fn new(weight: f64) -> Self {
        Ewma { weight, mean: None }
    }

    fn add(&mut self, d: Duration) {
        let x = d.as_secs_f64();
        self.mean = Some(self.mean.map_or(x, |m| m + self.weight * (x - m)));
    }

    fn get(&self) -> Option<f64> {
        self.mean
    }
}

/// What the worker has measured, and the prediction it sheds by.
#[derive(Debug, Clone)]
pub(crate) struct Estimate {
    planes: usize,
    /// Worker time per frame taken (stacking, sharpness, warp).
    frame_cost: Ewma,
    /// Worker time per finish.
    finish_cost: Ewma,
    /// Camera time between frames.
    interval: Ewma,
    /// Camera time between the first frames of successive sweeps.
    period: Ewma,
    last_push: Option<(u64, Instant)>,
    last_start: Option<(u64, Instant)>,
}

impl Estimate {
    pub fn new(planes: usize) -> Self {
        Estimate {
            planes,
            // A CPU stacker's cost comes in batches of up to 8 frames.
            frame_cost: Ewma::new(1.0 / 64.0),
            finish_cost: Ewma::new(0.25),
            interval: Ewma::new(1.0 / 64.0),
            period: Ewma::new(0.25),
            last_push: None,
            last_start: None,
        }
    }

    /// A frame of `sweep` pushed at `pushed_at` reached the worker; `first`:
    /// the first of its sweep to. The interval is measured within sweeps
    /// only (a sweep shed leaves a gap between the others).
    pub fn taken(&mut self, sweep: u64, pushed_at: Instant, first: bool) {
        if let Some((_, t)) = self.last_push.filter(|&(s, _)| s == sweep) {
            if let Some(gap) = pushed_at.checked_duration_since(t) {
                self.interval.add(gap);
            }
        }
        self.last_push = Some((sweep, pushed_at));
        if first {
            if let Some((s, t)) = self.last_start.filter(|&(s, _)| sweep > s) {
                if let Some(gap) = pushed_at.checked_duration_since(t) {
                    self.period
                        .add(gap / (sweep - s).min(u32::MAX as u64) as u32);
                }
            }
            self.last_start = Some((sweep, pushed_at));
        }
    }

    pub fn frame_cost(&mut self, d: Duration) {
        self.frame_cost.add(d);
    }

    pub fn finish_cost(&mut self, d: Duration) {
        self.finish_cost.add(d);
    }

    /// The measured sweep period.
    pub fn period(&self) -> Option<Duration> {
        self.period.get().map(Duration::from_secs_f64)
    }

    /// The latency of a sweep whose frame taken now waited `lag` in the ring,
    /// `before` frames of the sweep having been taken earlier: that lag
    /// grows (or shrinks) by the frame cost less the frame interval for
    /// every frame still to come, then the last frame and the finish follow.
    /// Costs not measured yet count as zero.
    pub fn predict(&self, lag: Duration, before: usize) -> Duration {
        let c = self.frame_cost.get().unwrap_or(0.0);
        let f = self.finish_cost.get().unwrap_or(0.0);
        let p = self.interval.get().unwrap_or(0.0);
        let frames = match (self.period.get(), p) {
            (Some(period), p) if p > 0.0 => (period / p).round().max(1.0),
            _ => self.planes as f64,
        };
        let rest = (frames - 1.0 - before as f64).max(0.0);
        let last = (lag.as_secs_f64() + rest * (c - p)).max(0.0);
        Duration::from_secs_f64(last + c + f)
    }

    /// Whether such a sweep should be shed under `max`: predicted later than
    /// the bound. Where even a sweep begun at once (no lag) would be later
    /// than the bound, the bound cannot be met and shedding everything would
    /// deliver nothing: then only sweeps predicted later than that fresh one
    /// by a quarter period are shed, so results come as early as the stacker
    /// allows.
    pub fn late(&self, max: MaxLatency, lag: Duration, before: usize) -> bool {
        let Some(bound) = max.bound(self.period()) else {
            return false;
        };
        let fresh = self.predict(Duration::ZERO, 0);
        let limit = if fresh <= bound {
            bound
        } else {
            fresh + self.period().unwrap_or(bound) / 4
        };
        self.predict(lag, before) > limit
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: Duration = Duration::from_millis(1);

    /// Frames every `p`, sweeps of `n`, frames costing `c`, finishes `f`.
    fn measured(n: usize, p: Duration, c: Duration, f: Duration) -> Estimate {
        let t0 = Instant::now();
        let mut e = Estimate::new(n);
        for i in 0..4 * n {
            e.taken((i / n) as u64, t0 + p * i as u32, i % n == 0);
            e.frame_cost(c);
        }
        e.finish_cost(f);
        e
    }

    #[test]
    fn the_period_and_the_bound_follow_the_push_times() {
        let e = measured(10, MS, MS / 2, MS);
        assert_eq!(e.period(), Some(10 * MS));
        assert_eq!(MaxLatency::TwoSweeps.bound(e.period()), Some(20 * MS));
        assert_eq!(MaxLatency::TwoSweeps.bound(None), None);
        assert_eq!(MaxLatency::Unbounded.bound(e.period()), None);
        assert_eq!(MaxLatency::from_ms(0.0).unwrap(), MaxLatency::Unbounded);
        assert_eq!(
            MaxLatency::from_ms(2.5).unwrap(),
            MaxLatency::Within(Duration::from_micros(2500))
        );
        assert!(MaxLatency::from_ms(-1.0).is_err() && MaxLatency::from_ms(f64::NAN).is_err());
        assert!(MaxLatency::Within(Duration::ZERO).validate().is_err());
    }

    #[test]
    fn a_worker_that_keeps_up_is_never_late() {
        let e = measured(10, MS, MS / 2, MS);
        // Behind by 5 ms at the first frame: it catches up half a frame a frame.
        let t = e.predict(5 * MS, 0);
        assert!((t.as_secs_f64() - 2.0e-3).abs() < 1e-6, "{t:?}");
        assert!(!e.late(MaxLatency::TwoSweeps, 5 * MS, 0));
        assert!(e.late(MaxLatency::TwoSweeps, 25 * MS, 9));
    }

    #[test]
    fn a_slow_worker_falls_behind_over_the_sweep() {
        // Three times slower: a fresh sweep comes 22 ms late, more than two
        // periods, and is stacked anyway; one begun 5 ms behind it is shed.
        let e = measured(10, MS, 3 * MS, MS);
        let t = e.predict(Duration::ZERO, 0);
        assert!((t.as_secs_f64() - 22.0e-3).abs() < 1e-6, "{t:?}");
        assert!(!e.late(MaxLatency::TwoSweeps, Duration::ZERO, 0));
        assert!(e.late(MaxLatency::TwoSweeps, 5 * MS, 0));
        assert!(!e.late(MaxLatency::Within(30 * MS), 5 * MS, 0));
        // Twice slower: a fresh sweep makes it, one begun 12 ms late does not.
        let e = measured(10, MS, 2 * MS, MS);
        assert!(!e.late(MaxLatency::TwoSweeps, Duration::ZERO, 0));
        assert!(e.late(MaxLatency::TwoSweeps, 12 * MS, 0));
        assert!(!e.late(MaxLatency::Unbounded, 1000 * MS, 0));
    }

    #[test]
    fn a_bound_no_sweep_can_meet_sheds_only_the_stale_sweeps() {
        // Four times slower: a fresh sweep comes 32 ms late, over the 20 ms
        // bound. It is stacked; one that begins a period behind is shed.
        let e = measured(10, MS, 4 * MS, MS);
        assert_eq!(e.predict(Duration::ZERO, 0), 32 * MS);
        assert!(!e.late(MaxLatency::TwoSweeps, Duration::ZERO, 0));
        assert!(!e.late(MaxLatency::TwoSweeps, 2 * MS, 0));
        assert!(e.late(MaxLatency::TwoSweeps, 10 * MS, 0));
    }

    #[test]
    fn the_shared_bound_round_trips() {
        for m in [
            MaxLatency::TwoSweeps,
            MaxLatency::Unbounded,
            MaxLatency::Within(Duration::from_micros(1234)),
        ] {
            assert_eq!(SharedBound::new(m).get(), m);
        }
    }
}
