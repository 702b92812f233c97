//! Which vector extension the CPU paths are compiled for at run time, and
//! running code compiled for it: the one detection every hot loop (the
//! stacker, the focus measures, the PNG decoder, the NCC) dispatches on.
//!
//! Soundness is by type: a [`Simd`] is only made by [`simd_level`] (or
//! lowered from one, [`Simd::capped`]), so a `Simd` names extensions the CPU
//! has, and a safe function that calls code compiled for `simd.level()` is
//! sound whatever `Simd` it is given.

/// A vector extension the hot loops have variants for, in increasing order.
#[derive(Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Debug)]
pub(crate) enum Level {
    Baseline,
    /// AVX2.
    #[cfg(target_arch = "x86_64")]
    Avx2,
    /// AVX-512 F and BW (which imply AVX2 and FMA).
    #[cfg(target_arch = "x86_64")]
    Avx512,
}

/// Extensions this CPU has: only [`simd_level`] makes one (the fields are
/// private), so holding a `Simd` proves them.
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
pub(crate) struct Simd {
    level: Level,
    /// FMA as well (always with [`Level::Avx512`]).
    fma: bool,
}

/// The best the CPU has (AVX-512 F and BW, else AVX2); `ALLFOCUS_SIMD=
/// baseline|avx2|avx512` caps it, so that tests and benchmarks can compare
/// the paths on one machine.
pub(crate) fn simd_level() -> Simd {
    #[cfg(target_arch = "x86_64")]
    {
        let forced = std::env::var("ALLFOCUS_SIMD").ok();
        let allow = |level: &str| forced.as_deref().is_none_or(|f| f == level);
        if allow("avx512")
            && std::is_x86_feature_detected!("avx512bw")
            && std::is_x86_feature_detected!("avx512f")
        {
            return Simd {
                level: Level::Avx512,
                fma: true,
            };
        }
        if allow("avx2") && std::is_x86_feature_detected!("avx2") {
            return Simd {
                level: Level::Avx2,
                fma: std::is_x86_feature_detected!("fma"),
            };
        }
    }
    Simd::BASELINE
}

impl Simd {
    /// The baseline, which every CPU of the target has.
    pub(crate) const BASELINE: Simd = Simd {
        level: Level::Baseline,
        fma: false,
    };

    /// The vector extension.
    pub(crate) fn level(self) -> Level {
        self.level
    }

    /// Whether the CPU has FMA as well as [`Simd::level`] (never at the
    /// baseline).
    pub(crate) fn fma(self) -> bool {
        self.fma
    }

    /// This level or `max`, whichever is lower (a CPU has every level below
    /// the one it has).
    #[cfg(test)]
    pub(crate) fn capped(self, max: Level) -> Simd {
        if self.level <= max {
            self
        } else if max == Level::Baseline {
            Simd::BASELINE
        } else {
            Simd { level: max, ..self }
        }
    }

    /// Runs `f` compiled for this extension. `f` is inlined into a function
    /// with the extension's target features, and with it the loops `f`
    /// inlines; a loop left in a function of its own is compiled for the
    /// baseline's SSE2 (as the RGB copy and the other focus measures were,
    /// at a half to a quarter of the speed).
    #[inline(always)]
    pub(crate) fn run<R>(self, f: impl FnOnce() -> R) -> R {
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx512f,avx512bw,avx2")]
        fn avx512<R>(f: impl FnOnce() -> R) -> R {
            f()
        }
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx2")]
        fn avx2<R>(f: impl FnOnce() -> R) -> R {
            f()
        }
        match self.level {
            // SAFETY: a `Simd` of these levels is only made on CPUs that have them.
            #[cfg(target_arch = "x86_64")]
            Level::Avx512 => unsafe { avx512(f) },
            #[cfg(target_arch = "x86_64")]
            Level::Avx2 => unsafe { avx2(f) },
            Level::Baseline => f(),
        }
    }
}
