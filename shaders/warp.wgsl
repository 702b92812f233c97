// The warp of one frame into the reference geometry, bicubic in fixed
// point, integers only (docs/design.md, "Where new code goes": the align
// stage). For output pixel (x, y) the frame is sampled at the fixed-point
// coordinate
//
//   U = col_u[x] + row_u[y],  V = col_v[x] + row_v[y]   (1/256 px, i32)
//
// from the host's tables (`align::warp::Tables` in src/align/warp.rs, which
// hold all the floating point), clamped to [0, (w - 1) 256] x [0, (h - 1) 256];
// x0 = U >> 8, fx = U & 255, the taps x0 - 1 .. x0 + 2 clamped to the frame
// (the border pixels repeat; rows likewise), and the Catmull-Rom weights
// `cubic_weights()[fx]` (4 integers summing to 2^11, uploaded after the
// tables): each tap row (sum w v + 2^10) >> 11, then the column the same,
// clamped to the sample range; every sum below 65535 2^11 1.25 < 2^31 in i32.
// CPU twin: `warp_invocation` in src/gpu/twin/warp.rs; both agree with
// `align::warp::warp_into` bit for bit.
//
// One invocation writes one u32 word of the output rows `band.y0 ..
// band.y0 + band.rows`, each `band.row_words` words long (the stacker's frame
// slot: 4 Gray8, 2 Gray16 or 4/3 RGB pixels a word, bytes past the row's
// pixels zero); the frame is read as its bytes packed into words, rows not
// padded (Gray16 little-endian).

// WarpParams and WarpBand: shaders/common.wgsl.

@group(0) @binding(0) var<uniform> warp: WarpParams;
@group(0) @binding(1) var<uniform> band: WarpBand;
// The frame's bytes, little-endian in words.
@group(0) @binding(2) var<storage, read> src: array<u32>;
// col_u[width], col_v[width], row_u[height], row_v[height], then the cubic
// weights: 256 fractions x 4 taps.
@group(0) @binding(3) var<storage, read> coords: array<i32>;
@group(0) @binding(4) var<storage, read_write> out: array<u32>;

const ONE: i32 = 256;

fn src_byte(a: u32) -> u32 {
    return (src[a >> 2u] >> (8u * (a & 3u))) & 0xffu;
}

// Sample `ch` of frame pixel i (Gray8: byte i; Gray16: bytes 2i, 2i + 1;
// RGB: byte 3i + ch).
fn load(i: u32, ch: u32) -> u32 {
    if (band.format == 1u) {
        let a = 2u * i;
        // 2-byte aligned: both bytes in one word.
        return (src[a >> 2u] >> (8u * (a & 3u))) & 0xffffu;
    } else if (band.format == 2u) {
        return src_byte(3u * i + ch);
    }
    return src_byte(i);
}

// Sample `ch` of output pixel (x, y).
fn sample(x: u32, y: u32, ch: u32) -> u32 {
    let w = i32(warp.width);
    let h = i32(warp.height);
    let u0 = coords[x] + coords[u32(2 * w) + y];
    let v0 = coords[u32(w) + x] + coords[u32(2 * w + h) + y];
    let sw = warp.src_width;
    let sh = warp.src_height;
    let u = clamp(u0, 0, (i32(sw) - 1) * ONE);
    let v = clamp(v0, 0, (i32(sh) - 1) * ONE);
    let x0 = u32(u >> 8u);
    let y0 = u32(v >> 8u);
    // The cubic weights follow the coordinate tables: 4 per fraction.
    let table = u32(2 * w + 2 * h);
    let fx = u32(u & (ONE - 1));
    let fy = u32(v & (ONE - 1));
    var col = 0;
    for (var r = 0u; r < 4u; r++) {
        let yy = min(max(y0 + r, 1u) - 1u, sh - 1u);
        var row = 0;
        for (var i = 0u; i < 4u; i++) {
            let xx = min(max(x0 + i, 1u) - 1u, sw - 1u);
            row += i32(load(yy * sw + xx, ch)) * coords[table + 4u * fx + i];
        }
        col += ((row + 1024) >> 11u) * coords[table + 4u * fy + r];
    }
    let top = select(255, 65535, band.format == 1u);
    return u32(clamp((col + 1024) >> 11u, 0, top));
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) id: vec3<u32>) {
    let wx = id.x;
    let row = id.y;
    if (wx >= band.row_words || row >= band.rows) {
        return;
    }
    let y = band.y0 + row;
    var word = 0u;
    if (band.format == 1u) {
        for (var k = 0u; k < 2u; k++) {
            let x = 2u * wx + k;
            if (x < warp.width) {
                word |= sample(x, y, 0u) << (16u * k);
            }
        }
    } else {
        let bpp = select(1u, 3u, band.format == 2u);
        for (var k = 0u; k < 4u; k++) {
            let a = 4u * wx + k;
            let x = a / bpp;
            if (x < warp.width) {
                word |= sample(x, y, a % bpp) << (8u * k);
            }
        }
    }
    out[row * band.row_words + wx] = word;
}
