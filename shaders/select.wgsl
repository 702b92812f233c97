// The running max-focus selection over a batch of frames (paper A §III.C, the
// AIF of paper B Eq. (1)): for every pixel, k* is the LOWEST plane whose IQM
// equals the maximum, so a strictly greater IQM wins and ties keep the lower
// plane; the comparison is on (IQM, 0xFFFF - k). Beside the best plane it keeps
// the IQM of the planes next to it (for the sub-plane depth fit), the last
// frame's IQM and the running IQM sum (u32 lo/hi with carry: WGSL has no u64).
// The state is read and written once per batch of up to 16 frames.
// CPU twin: `select_invocation` in src/gpu/twin/select.rs (and `select_block` in
// src/stack/cpu/select.rs, whose Below/Above/None logic this repeats).

// The structs, BATCH, UNKNOWN, NO_SLOT and the F_* fields: shaders/common.wgsl;
// NARROW (every IQM fits 16 bits: the IQM slots hold two per word), from the
// host's specialisation constants.

@group(0) @binding(0) var<uniform> sweep: SweepParams;
@group(0) @binding(1) var<uniform> band: BandParams;
@group(0) @binding(2) var<uniform> batch: BatchParams;
// All frame slots of the band (for the AIF pixel of the winning frame).
@group(0) @binding(3) var<storage, read> frames: array<u32>;
// All IQM slots of the band.
@group(0) @binding(4) var<storage, read> iqm: array<u32>;
@group(0) @binding(5) var<storage, read_write> state: array<vec4<u32>>;
// Per frame slot, per band row: the span [x0, x1) of pixels the frame covers
// (`stack::Cover`); outside it the frame's focus value counts as 0.
@group(0) @binding(6) var<storage, read> cover: array<vec2<u32>>;

// The input pixel (x, y) of frame slot `slot`, as stored in the AIF: grey
// value, or R | G << 8 | B << 16.
fn pixel(slot: u32, x: u32, y: u32) -> u32 {
    let bpp = select(select(3u, 2u, sweep.format == 1u), 1u, sweep.format == 0u);
    let base = slot * band.slot_words + (y - band.py0) * band.row_words;
    var v = 0u;
    for (var i = 0u; i < bpp; i++) {
        let b = x * bpp + i;
        v |= ((frames[base + (b >> 2u)] >> (8u * (b & 3u))) & 0xffu) << (8u * i);
    }
    return v;
}

// The IQM of quad q in IQM slot `slot`.
fn load_iqm(slot: u32, q: u32) -> vec4<u32> {
    let base = slot * band.iqm_words;
    if (NARROW) {
        let lo = iqm[base + 2u * q];
        let hi = iqm[base + 2u * q + 1u];
        return vec4<u32>(lo & 0xffffu, lo >> 16u, hi & 0xffffu, hi >> 16u);
    }
    let o = base + 4u * q;
    return vec4<u32>(iqm[o], iqm[o + 1u], iqm[o + 2u], iqm[o + 3u]);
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
    var best_iqm = state[F_BEST_IQM * n + q];
    var best_inv = state[F_BEST_INV * n + q];
    var sum_lo = state[F_SUM_LO * n + q];
    var sum_hi = state[F_SUM_HI * n + q];
    var left = state[F_LEFT * n + q];
    var right = state[F_RIGHT * n + q];
    var prev = state[F_PREV * n + q];
    var won = vec4<u32>(NO_SLOT);
    let unknown = vec4<u32>(UNKNOWN);
    // A fixed trip count, so that the loop unrolls; frames past `count` are
    // masked out.
    for (var f = 0u; f < BATCH; f++) {
        let fp = batch.frames[f];
        let span = cover[fp.slot * band.rows + row];
        let xs = vec4<u32>(qx * 4u) + vec4<u32>(0u, 1u, 2u, 3u);
        let inside = (xs >= vec4<u32>(span.x)) & (xs < vec4<u32>(span.y));
        let v = select(vec4<u32>(0u), load_iqm(fp.slot, q), inside);
        let inv = vec4<u32>(fp.inv_plane);
        let is_live = f < batch.count;
        let live = vec4<bool>(is_live);
        let better = ((v > best_iqm) | ((v == best_iqm) & (inv > best_inv))) & live;
        let below = fp.neighbour == 0u && is_live;
        let above = fp.neighbour == 1u && is_live;
        // A new best keeps the previous frame's IQM on its side (k - 1 on an
        // up-sweep, k + 1 on a down-sweep); otherwise the frame just after
        // the best plane is its neighbour on that side.
        let left_if_better = select(unknown, prev, below);
        let right_if_better = select(unknown, prev, above);
        let left_else = select(left, v, (best_inv == inv - 1u) & vec4<bool>(above));
        let right_else = select(right, v, (best_inv == inv + 1u) & vec4<bool>(below));
        left = select(left_else, left_if_better, better);
        right = select(right_else, right_if_better, better);
        best_iqm = select(best_iqm, v, better);
        best_inv = select(best_inv, inv, better);
        won = select(won, vec4<u32>(fp.slot), better);
        // prev and the sum (u32 lo/hi with carry) see live frames only.
        let add = select(vec4<u32>(0u), v, live);
        prev = select(prev, v, live);
        let lo = sum_lo + add;
        sum_hi += select(vec4<u32>(0u), vec4<u32>(1u), lo < add);
        sum_lo = lo;
    }
    var aif = state[F_AIF * n + q];
    let y = band.y0 + row;
    for (var j = 0u; j < 4u; j++) {
        if (won[j] != NO_SLOT) {
            aif[j] = pixel(won[j], qx * 4u + j, y);
        }
    }
    state[F_BEST_IQM * n + q] = best_iqm;
    state[F_BEST_INV * n + q] = best_inv;
    state[F_SUM_LO * n + q] = sum_lo;
    state[F_SUM_HI * n + q] = sum_hi;
    state[F_AIF * n + q] = aif;
    state[F_LEFT * n + q] = left;
    state[F_RIGHT * n + q] = right;
    state[F_PREV * n + q] = prev;
}
