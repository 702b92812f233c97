// The focus measures other than IQM (`FocusMeasure` in src/focus.rs) for one
// frame over one band of rows, in two passes:
//
//   `point`: the per-pixel value P(x,y) of every row the band's area sums read
//            (rows y0 - a .. y0 + rows - 1 + a, clamped to the image):
//              MLAP      |2I - I(x-s,y) - I(x+s,y)| + |2I - I(x,y-s) - I(x,y+s)|,
//                        s = the dispersion radius
//              TENENGRAD Gx^2 + Gy^2 of the 3x3 Sobel operator
//              VARIANCE  I itself
//            reads outside the image clamped to the edge;
//   `main`:  the sums over the clamped (2a+1)^2 area of the band's pixels,
//              MLAP, TENENGRAD  sum P
//              VARIANCE         n sum P^2 - (sum P)^2,  n = (2a+1)^2
//            written to the frame's focus slot in the layout `iqm.wgsl`
//            writes (4 words per quad, or 2 when NARROW), so that
//            `select.wgsl` reads either.
//
// All in u32: every value and partial sum fits 32 bits (FocusMeasure::validate),
// and the variance's wrapping difference is exact because its result does.
// CPU twins: `measure_point_invocation` and `measure_area_invocation` in
// src/gpu/twin/measure.rs, loop for loop.

// SweepParams, BandParams and the measure codes (MLAP, TENENGRAD, VARIANCE):
// shaders/common.wgsl. From the host's specialisation constants, set from
// SweepParams when the pipelines are built so that the loops have constant
// trip counts: MEASURE, A and FORMAT (the measure, the area radius and the
// pixel format) and NARROW (every focus value fits 16 bits: the slot holds
// two per word).

@group(0) @binding(0) var<uniform> sweep: SweepParams;
@group(0) @binding(1) var<uniform> band: BandParams;
// `point`: this frame's slot, the band's rows with their halo.
@group(0) @binding(2) var<storage, read> frame: array<u32>;
// `point` writes the per-pixel values, `stride` per row, from image row
// y0 - min(y0, a); `main` reads them.
@group(0) @binding(3) var<storage, read_write> point_out: array<u32>;
@group(0) @binding(4) var<storage, read> point_in: array<u32>;
// `main`: this frame's focus slot.
@group(0) @binding(5) var<storage, read_write> focus: array<u32>;

fn bytes_per_pixel() -> u32 {
    return select(select(3u, 2u, FORMAT == 1u), 1u, FORMAT == 0u);
}

fn byte_at(b: u32) -> u32 {
    return (frame[b >> 2u] >> (8u * (b & 3u))) & 0xffu;
}

// The focus sample (grey value, or luma Y = (77 R + 150 G + 29 B + 128) >> 8)
// at (x, y), both clamped to the image.
fn sample(x: i32, y: i32) -> i32 {
    let xc = u32(clamp(x, 0, i32(sweep.width) - 1));
    let yc = u32(clamp(y, 0, i32(sweep.height) - 1));
    let b = (yc - band.py0) * band.row_words * 4u + xc * bytes_per_pixel();
    var v = byte_at(b);
    if (FORMAT == 1u) {
        v = v | (byte_at(b + 1u) << 8u);
    } else if (FORMAT == 2u) {
        v = (77u * v + 150u * byte_at(b + 1u) + 29u * byte_at(b + 2u) + 128u) >> 8u;
    }
    return i32(v);
}

// First image row of the point rows.
fn point_row0() -> u32 {
    return band.y0 - min(band.y0, A);
}

// Invocation (x, t): P at column x of point row t.
@compute @workgroup_size(64)
fn point(@builtin(global_invocation_id) id: vec3<u32>) {
    let y0 = point_row0();
    let y = y0 + id.y;
    let yend = min(band.y0 + band.rows + A, sweep.height);
    if (id.x >= sweep.width || y >= yend) {
        return;
    }
    let x = i32(id.x);
    let yi = i32(y);
    var v = 0u;
    if (MEASURE == MLAP) {
        let s = i32(sweep.dispersion_radius);
        let c = 2 * sample(x, yi);
        v = u32(abs(c - sample(x - s, yi) - sample(x + s, yi))
            + abs(c - sample(x, yi - s) - sample(x, yi + s)));
    } else if (MEASURE == TENENGRAD) {
        let nw = sample(x - 1, yi - 1);
        let n = sample(x, yi - 1);
        let ne = sample(x + 1, yi - 1);
        let w = sample(x - 1, yi);
        let e = sample(x + 1, yi);
        let sw = sample(x - 1, yi + 1);
        let s = sample(x, yi + 1);
        let se = sample(x + 1, yi + 1);
        let gx = ne + 2 * e + se - nw - 2 * w - sw;
        let gy = sw + 2 * s + se - nw - 2 * n - ne;
        v = u32(gx * gx + gy * gy);
    } else {
        v = u32(sample(x, yi));
    }
    point_out[id.y * band.stride + id.x] = v;
}

// Invocation (qx, row): the area sums of the quad's 4 pixels. Each row of the
// area adds its 4 + 2a clamped columns to the pixels whose area holds them.
@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) id: vec3<u32>) {
    let qpr = band.stride / 4u;
    let qx = id.x;
    let row = id.y;
    if (qx >= qpr || row >= band.rows) {
        return;
    }
    let y0 = point_row0();
    let y = band.y0 + row;
    let x0 = i32(qx * 4u) - i32(A);
    let wmax = i32(sweep.width) - 1;
    let hmax = i32(sweep.height) - 1;
    var s1 = vec4<u32>(0u);
    var s2 = vec4<u32>(0u);
    for (var j = 0u; j <= 2u * A; j++) {
        let yy = u32(clamp(i32(y) - i32(A) + i32(j), 0, hmax));
        let base = (yy - y0) * band.stride;
        for (var i = 0u; i < 4u + 2u * A; i++) {
            let v = point_in[base + u32(clamp(x0 + i32(i), 0, wmax))];
            for (var k = 0u; k < 4u; k++) {
                if (i >= k && i <= k + 2u * A) {
                    s1[k] += v;
                    if (MEASURE == VARIANCE) {
                        s2[k] += v * v;
                    }
                }
            }
        }
    }
    var acc = s1;
    if (MEASURE == VARIANCE) {
        let n = (2u * A + 1u) * (2u * A + 1u);
        acc = n * s2 - s1 * s1;
    }
    let q = row * qpr + qx;
    if (NARROW) {
        focus[2u * q] = acc.x | (acc.y << 16u);
        focus[2u * q + 1u] = acc.z | (acc.w << 16u);
    } else {
        focus[4u * q] = acc.x;
        focus[4u * q + 1u] = acc.y;
        focus[4u * q + 2u] = acc.z;
        focus[4u * q + 3u] = acc.w;
    }
}
