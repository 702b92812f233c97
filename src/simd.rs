//! Which vector extension the CPU paths are compiled for at run time, and
//! running code compiled for it.

/// A vector extension the hot loops have variants for.
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
pub(crate) enum Simd {
    Baseline,
    #[cfg(target_arch = "x86_64")]
    Avx2,
    #[cfg(target_arch = "x86_64")]
    Avx512,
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
            return Simd::Avx512;
        }
        if allow("avx2") && std::is_x86_feature_detected!("avx2") {
            return Simd::Avx2;
        }
    }
    Simd::Baseline
}

impl Simd {
    /// Runs `f` compiled for this extension. `f` is inlined into a function
    /// with the extension's target features, and with it the loops `f`
    /// inlines; a loop left in a function of its own is compiled for the
    /// baseline's SSE2 (as the RGB copy and the other focus measures were,
    /// at a half to a quarter of the speed). Only for a level
    /// [`simd_level`] returned.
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
        match self {
            // SAFETY: `simd_level` returns these only on CPUs that have them.
            #[cfg(target_arch = "x86_64")]
            Simd::Avx512 => unsafe { avx512(f) },
            #[cfg(target_arch = "x86_64")]
            Simd::Avx2 => unsafe { avx2(f) },
            Simd::Baseline => f(),
        }
    }
}
