// Finalisation of a sweep, per pixel: HEIGHT = floor(256 k* / N) of paper B
// Eq. (1), the depth in um above plane 0 refined by a 3-point fit of the IQM at
// k* - 1, k*, k* + 1 (plane spacing d = SWING / N, paper B Eq. (2)), and the
// confidence 1 - mean / max of the pixel's focus curve.
// CPU twin: `finalize_pixel`, `peak_offset` and `fast_ln` in src/stack/mod.rs,
// formula for formula in f32 (a device may round a division or fuse a
// multiply-add differently, so floats agree within a tolerance).

// SweepParams, BandParams and the F_* / O_* fields: shaders/common.wgsl.

@group(0) @binding(0) var<uniform> sweep: SweepParams;
@group(0) @binding(1) var<uniform> band: BandParams;
@group(0) @binding(2) var<storage, read> state: array<vec4<u32>>;
@group(0) @binding(3) var<storage, read_write> out: array<vec4<u32>>;

// ln x for a positive, normal f32: the exponent plus the series
// ln m = 2 atanh((m - 1) / (m + 1)) on the mantissa m in [1, 2). Twin of
// `fast_ln`; the built-in `log` differs from it by a few ulp.
fn fast_ln(x: f32) -> f32 {
    let bits = bitcast<u32>(x);
    let exponent = i32((bits >> 23u) & 0xffu) - 127;
    let m = bitcast<f32>((bits & 0x007fffffu) | 0x3f800000u);
    let t = (m - 1.0) / (m + 1.0);
    let t2 = t * t;
    let series = 1.0 + t2 * (1.0 / 3.0 + t2 * (1.0 / 5.0 + t2 * (1.0 / 7.0 + t2 * (1.0 / 9.0))));
    return f32(exponent) * 0.6931471805599453 + 2.0 * t * series;
}

// Sub-plane offset of the peak: 3-point Gaussian fit, parabola where a value
// is zero, 0 where the curve is not concave; clamped to +-1/2. Both fits are
// computed and one selected, as in `peak_offset`.
fn peak_offset(left: u32, centre: u32, right: u32) -> f32 {
    let l = f32(left);
    let c = f32(centre);
    let r = f32(right);
    let gaussian = left > 0u && centre > 0u && right > 0u;
    let ll = fast_ln(l);
    let lc = fast_ln(c);
    let lr = fast_ln(r);
    let num = select(l - r, ll - lr, gaussian);
    let den = select(2.0 * (l - 2.0 * c + r), 2.0 * (ll - 2.0 * lc + lr), gaussian);
    let offset = num / den;
    if (den < 0.0) {
        return clamp(offset, -0.5, 0.5);
    }
    return 0.0;
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) id: vec3<u32>) {
    let qpr = band.stride / 4u;
    let qx = id.x;
    let row = id.y;
    if (qx >= qpr || row >= band.rows) {
        return;
    }
    let n = band.rows * qpr;
    let q = row * qpr + qx;
    let best_iqm = state[F_BEST_IQM * n + q];
    let best_inv = state[F_BEST_INV * n + q];
    let sum_lo = state[F_SUM_LO * n + q];
    let sum_hi = state[F_SUM_HI * n + q];
    let left = state[F_LEFT * n + q];
    let right = state[F_RIGHT * n + q];
    var plane_height: vec4<u32>;
    var depth: vec4<u32>;
    var conf: vec4<u32>;
    for (var j = 0u; j < 4u; j++) {
        let plane = 0xffffu - best_inv[j];
        let interior = plane > 0u && plane + 1u < sweep.planes;
        let refine = interior && left[j] != UNKNOWN && right[j] != UNKNOWN;
        let offset = peak_offset(left[j], best_iqm[j], right[j]);
        let depth_um = (f32(plane) + select(0.0, offset, refine)) * sweep.plane_um;
        let sum = f32(sum_hi[j]) * 4294967296.0 + f32(sum_lo[j]);
        let mean = sum / f32(sweep.planes);
        let ratio = max(1.0 - mean / f32(best_iqm[j]), 0.0);
        let confidence = select(0.0, ratio, best_iqm[j] > 0u);
        let height = (256u * plane) / sweep.planes;
        plane_height[j] = plane | (height << 16u);
        depth[j] = bitcast<u32>(depth_um);
        conf[j] = bitcast<u32>(confidence);
    }
    out[O_META * n + q] = plane_height;
    out[O_PEAK * n + q] = best_iqm;
    out[O_DEPTH * n + q] = depth;
    out[O_CONF * n + q] = conf;
    out[O_AIF * n + q] = state[F_AIF * n + q];
}
