// IQM of paper A Eq. (1) (Hatta et al.) for one frame, over one band of rows:
//
//   D(x,y)   = sum_{|p|<=r,|q|<=r} |I(x,y) - I(clamp(x+p), clamp(y+q))|
//   IQM(x,y) = sum_{|i|<=a,|j|<=a} D(clamp(x+i), clamp(y+j))
//
// in u32, reads outside the image clamped to the edge. One invocation walks a
// segment of rows for a quad of 4 adjacent columns, keeping a sliding window of
// samples and a ring of horizontal D sums in registers: no shared memory and no
// barriers (on lavapipe a 16x16 shared-memory tile kernel is 20x slower).
// CPU twin: `iqm_invocation` in src/gpu/twin/iqm.rs, loop for loop.

// SweepParams and BandParams: shaders/common.wgsl. From the host's
// specialisation constants (`gpu::shader` in src/gpu/shader.rs), set from
// SweepParams when the pipeline is built so that every loop has a constant
// trip count and unrolls into registers:
//   R, A, FORMAT  r, a and the pixel format;
//   NARROW        every IQM fits 16 bits: the slot holds two per word;
//   MAX_WR        2 r + 1 window rows, r <= 8
//   MAX_WC        4 + 2 (a + r) window columns, a <= 16
//   MAX_DC        4 + 2 a columns of D
//   MAX_WORDS     words under one window row (RGB, a + r = 24)
//   MAX_RING      2 a + 1 rows of horizontal sums
// the array sizes for this sweep's radii (WGSL cannot size a private array by
// an override, and arrays sized for the largest radii make lavapipe compile
// the kernel ~4x slower).

@group(0) @binding(0) var<uniform> sweep: SweepParams;
@group(0) @binding(1) var<uniform> band: BandParams;
// This frame's slot: the band's rows with their halo, rows padded to `stride`.
@group(0) @binding(2) var<storage, read> frame: array<u32>;
// This frame's IQM slot: per quad, 4 words, or 2 when NARROW.
@group(0) @binding(3) var<storage, read_write> iqm: array<u32>;

// Samples of rows dr - r .. dr + r, columns 4 qx - (a + r) .. 4 qx + 3 + (a + r).
var<private> win: array<array<u32, MAX_WC>, MAX_WR>;
// Horizontal D sums of the last 2 a + 1 D rows, oldest first.
var<private> ring: array<vec4<u32>, MAX_RING>;

fn bytes_per_pixel() -> u32 {
    return select(select(3u, 2u, FORMAT == 1u), 1u, FORMAT == 0u);
}

fn byte_of(word: u32, b: i32) -> u32 {
    return (word >> (8u * u32(b & 3))) & 0xffu;
}

// Loads the focus samples of image row `y` into window row `t` (luma for RGB:
// Y = (77 R + 150 G + 29 B + 128) >> 8), columns clamped to the image.
fn load_row(t: u32, y: u32, qx: u32) {
    let bpp = i32(bytes_per_pixel());
    let h = i32(A + R);
    let wc = 4u + 2u * (A + R);
    let kmin = (-bpp * h) >> 2u;
    let kmax = (bpp * (4 + h) - 1) >> 2u;
    let base = (y - band.py0) * band.row_words;
    var words: array<u32, MAX_WORDS>;
    for (var k = kmin; k <= kmax; k++) {
        let wi = clamp(i32(qx) * bpp + k, 0, i32(band.row_words) - 1);
        words[k - kmin] = frame[base + u32(wi)];
    }
    for (var o = 0u; o < wc; o++) {
        let b = bpp * (i32(o) - h) - 4 * kmin;
        let b0 = byte_of(words[b >> 2u], b);
        var v = b0;
        if (FORMAT == 1u) {
            v = b0 | (byte_of(words[(b + 1) >> 2u], b + 1) << 8u);
        } else if (FORMAT == 2u) {
            let g = byte_of(words[(b + 1) >> 2u], b + 1);
            let bl = byte_of(words[(b + 2) >> 2u], b + 2);
            v = (77u * b0 + 150u * g + 29u * bl + 128u) >> 8u;
        }
        win[t][o] = v;
    }
    // Columns outside the image read the edge column.
    let c0 = i32(qx * 4u) - h;
    for (var o = h - 1; o >= 0; o--) {
        win[t][o] = select(win[t][o], win[t][o + 1], c0 + o < 0);
    }
    for (var o = u32(h) + 1u; o < wc; o++) {
        win[t][o] = select(win[t][o], win[t][o - 1u], c0 + i32(o) >= i32(sweep.width));
    }
}

// Moves the window down to D row `dr`.
fn slide(dr: i32, qx: u32) {
    let wc = 4u + 2u * (A + R);
    for (var t = 0u; t < 2u * R; t++) {
        for (var o = 0u; o < wc; o++) {
            win[t][o] = win[t + 1u][o];
        }
    }
    load_row(2u * R, u32(clamp(dr + i32(R), 0, i32(sweep.height) - 1)), qx);
}

// D of the window's centre row at the 4 + 2a columns around the quad, then
// the horizontal area sums sum_{|i|<=a} D(clamp(x+i)) of the quad's 4 pixels.
fn area_row(qx: u32) -> vec4<u32> {
    let dc = 4u + 2u * A;
    let n = 2u * R + 1u;
    var d: array<u32, MAX_DC>;
    for (var i = 0u; i < dc; i++) {
        let c = win[R][i + R];
        var s = 0u;
        for (var q = 0u; q < n; q++) {
            for (var p = 0u; p < n; p++) {
                if (q != R || p != R) {
                    s += u32(abs(i32(c) - i32(win[q][i + p])));
                }
            }
        }
        d[i] = s;
    }
    let c0 = i32(qx * 4u) - i32(A);
    for (var i = i32(A) - 1; i >= 0; i--) {
        d[i] = select(d[i], d[i + 1], c0 + i < 0);
    }
    for (var i = A + 1u; i < dc; i++) {
        d[i] = select(d[i], d[i - 1u], c0 + i32(i) >= i32(sweep.width));
    }
    var s = 0u;
    for (var i = 0u; i <= 2u * A; i++) {
        s += d[i];
    }
    var hs = vec4<u32>(s, 0u, 0u, 0u);
    for (var j = 1u; j < 4u; j++) {
        s = s + d[j + 2u * A] - d[j - 1u];
        hs[j] = s;
    }
    return hs;
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) id: vec3<u32>) {
    let qpr = band.stride / 4u;
    let qx = id.x;
    let ys = band.y0 + id.y * band.seg_rows;
    let yend = band.y0 + band.rows;
    if (qx >= qpr || ys >= yend) {
        return;
    }
    let ye = min(ys + band.seg_rows, yend);
    let hmax = i32(sweep.height) - 1;
    // The window starts on D row clamp(ys - a).
    var dr = clamp(i32(ys) - i32(A), 0, hmax);
    for (var t = 0u; t <= 2u * R; t++) {
        load_row(t, u32(clamp(dr - i32(R) + i32(t), 0, hmax)), qx);
    }
    var hcur = area_row(qx);
    ring[0] = hcur;
    var acc = hcur;
    for (var j = 1u; j <= 2u * A; j++) {
        let want = clamp(i32(ys) - i32(A) + i32(j), 0, hmax);
        if (want != dr) {
            dr = want;
            slide(dr, qx);
            hcur = area_row(qx);
        }
        ring[j] = hcur;
        acc += hcur;
    }
    // Walk down: row y + 1 gains D row clamp(y + 1 + a) and drops the oldest.
    for (var y = ys; y < ye; y++) {
        let q = (y - band.y0) * qpr + qx;
        if (NARROW) {
            iqm[2u * q] = acc.x | (acc.y << 16u);
            iqm[2u * q + 1u] = acc.z | (acc.w << 16u);
        } else {
            iqm[4u * q] = acc.x;
            iqm[4u * q + 1u] = acc.y;
            iqm[4u * q + 2u] = acc.z;
            iqm[4u * q + 3u] = acc.w;
        }
        if (y + 1u == ye) {
            break;
        }
        let want = clamp(i32(y) + 1 + i32(A), 0, hmax);
        if (want != dr) {
            dr = want;
            slide(dr, qx);
            hcur = area_row(qx);
        }
        acc = acc + hcur - ring[0];
        for (var j = 0u; j < 2u * A; j++) {
            ring[j] = ring[j + 1u];
        }
        ring[2u * A] = hcur;
    }
}
