// Definitions every shader shares, prepended to each at load
// (`gpu::shader::source` in src/gpu/shader.rs), after the sweep's
// specialisation constants. The structs mirror the Rust `Pod` types
// (`SweepParams` in src/stack/mod.rs, `WarpParams` in src/align/warp.rs,
// `BandParams`, `PushParams`, `BatchParams` and `WarpBand` in
// src/gpu/layout.rs) field for field, and the constants
// their Rust namesakes in src/gpu/layout.rs and src/focus.rs: the unit tests
// of src/gpu/shader.rs check both (offsets and sizes through naga's layouter).

struct SweepParams {
    width: u32,
    height: u32,
    planes: u32,
    format: u32,
    dispersion_radius: u32,
    area_radius: u32,
    plane_um: f32,
    measure: u32,
}

struct BandParams {
    y0: u32,
    rows: u32,
    py0: u32,
    seg_rows: u32,
    stride: u32,
    row_words: u32,
    slot_words: u32,
    iqm_words: u32,
}

struct PushParams {
    plane: u32,
    inv_plane: u32,
    // 0: previous push was plane k - 1, 1: plane k + 1, 2: anything else.
    neighbour: u32,
    slot: u32,
}

struct BatchParams {
    count: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
    frames: array<PushParams, BATCH>,
}

// The warp's output and frame sizes (`warp.wgsl`).
struct WarpParams {
    width: u32,
    height: u32,
    src_width: u32,
    src_height: u32,
}

// The output rows one warp dispatch writes, and the format (`warp.wgsl`).
struct WarpBand {
    y0: u32,
    rows: u32,
    row_words: u32,
    format: u32,
}

const BATCH: u32 = 16u;
const UNKNOWN: u32 = 0xffffffffu;
const NO_SLOT: u32 = 0xffffffffu;
// Fields of `state`, each `quads` vec4s long.
const F_BEST_IQM: u32 = 0u;
const F_BEST_INV: u32 = 1u;
const F_SUM_LO: u32 = 2u;
const F_SUM_HI: u32 = 3u;
const F_AIF: u32 = 4u;
const F_LEFT: u32 = 5u;
const F_RIGHT: u32 = 6u;
const F_PREV: u32 = 7u;
// Fields of `out`, each `quads` vec4s long.
const O_META: u32 = 0u;
const O_PEAK: u32 = 1u;
const O_DEPTH: u32 = 2u;
const O_CONF: u32 = 3u;
const O_AIF: u32 = 4u;
// FocusMeasure::code().
const MLAP: u32 = 1u;
const TENENGRAD: u32 = 2u;
const VARIANCE: u32 = 3u;
