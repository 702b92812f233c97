//! The lane and sample types the kernels are generic over.
#[cfg(target_arch = "x86_64")]
use super::avx512;

/// An accumulator lane: u16 or u32.
pub(super) trait Lane:
    Widen + bytemuck::Pod + Default + Send + Sync + PartialEq + PartialOrd
{
    /// All ones: "not seen" for the neighbour values, and the true mask.
    const UNKNOWN: Self;
    const BITS: u32;
    /// Whether these lanes' AVX-512 selection takes the area's horizontal sum
    /// itself, from the vertical sums (narrow windows), rather than the IQM
    /// rows [`super::kernel::area_sum_row`] made.
    const KERNEL_SUMS_AREA: bool;
    /// The AVX-512 selection of one state row in these lanes.
    ///
    /// # Safety
    /// Only on CPUs that report AVX-512 F and BW.
    #[cfg(target_arch = "x86_64")]
    unsafe fn select_row_avx512(st: avx512::StateRow<'_, Self>, batch: &avx512::BatchRow<'_, Self>);
    fn from_u32(v: u32) -> Self;
    fn wadd(self, o: Self) -> Self;
    fn wsub(self, o: Self) -> Self;
    fn and(self, o: Self) -> Self;
    fn or(self, o: Self) -> Self;
    fn not(self) -> Self;
}

macro_rules! lane {
    ($t:ty, $kernel:path, $sums_area:expr) => {
        impl Lane for $t {
            const UNKNOWN: Self = <$t>::MAX;
            const BITS: u32 = <$t>::BITS;
            const KERNEL_SUMS_AREA: bool = $sums_area;
            #[cfg(target_arch = "x86_64")]
            #[inline(always)]
            unsafe fn select_row_avx512(
                st: avx512::StateRow<'_, Self>,
                batch: &avx512::BatchRow<'_, Self>,
            ) {
                // SAFETY: the caller's contract.
                unsafe { $kernel(st, batch) }
            }
            #[inline(always)]
            fn from_u32(v: u32) -> Self {
                v as $t
            }
            #[inline(always)]
            fn wadd(self, o: Self) -> Self {
                self.wrapping_add(o)
            }
            #[inline(always)]
            fn wsub(self, o: Self) -> Self {
                self.wrapping_sub(o)
            }
            #[inline(always)]
            fn and(self, o: Self) -> Self {
                self & o
            }
            #[inline(always)]
            fn or(self, o: Self) -> Self {
                self | o
            }
            #[inline(always)]
            fn not(self) -> Self {
                !self
            }
        }
    };
}
lane!(u16, avx512::select_row16, true);
lane!(u32, avx512::select_row32, false);

/// A value that widens to u32: a focus sample or a packed RGB pixel.
pub(super) trait Widen: Copy {
    fn to_u32(self) -> u32;
}

impl Widen for u32 {
    #[inline(always)]
    fn to_u32(self) -> u32 {
        self
    }
}

/// A focus sample: u8 (grey or luma) or u16.
pub(super) trait Sample: Widen + bytemuck::Pod + Default + Send + Sync {
    fn absdiff<L: Lane>(self, o: Self) -> L;
}

impl Sample for u8 {
    #[inline(always)]
    fn absdiff<L: Lane>(self, o: Self) -> L {
        L::from_u32(self.abs_diff(o) as u32)
    }
}

impl Widen for u8 {
    #[inline(always)]
    fn to_u32(self) -> u32 {
        self as u32
    }
}

impl Sample for u16 {
    #[inline(always)]
    fn absdiff<L: Lane>(self, o: Self) -> L {
        L::from_u32(self.abs_diff(o) as u32)
    }
}

impl Widen for u16 {
    #[inline(always)]
    fn to_u32(self) -> u32 {
        self as u32
    }
}
