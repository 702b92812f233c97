//! Buffers kept from one frame or sweep to the next.

/// Sizes `v` to `n` values of `zero`. A buffer too small is replaced by a
/// zeroed allocation rather than grown: fresh pages come zeroed from the
/// kernel, untouched until their first use (which may then fault them in on
/// another thread), where `resize` would write every zero on this one. A
/// large enough buffer is reused as it is, its tail set to `zero`.
pub(crate) fn resize_zeroed<T: Clone>(v: &mut Vec<T>, n: usize, zero: T) {
    if v.capacity() < n {
        *v = vec![zero; n];
    } else {
        v.resize(n, zero);
    }
}
