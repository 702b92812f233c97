/* A C acquisition loop on the allfocus C ABI (include/allfocus.h).
 *
 * It makes a synthetic focal sweep whose best plane rises from left to
 * right, stores each frame in a row-padded buffer as a camera would, pushes
 * an up-sweep and a down-sweep with their focal z, waits for the two results
 * and checks their index maps, then shows the error path.
 *
 * Build (after `cargo build --release`):
 *   cc -std=c99 -Wall -Wextra -I include examples/c/acquisition.c \
 *      -L target/release -lallfocus -Wl,-rpath,target/release -o acquisition
 * tests/ffi.rs builds and runs it.
 */
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>

#include "allfocus.h"

enum { PLANES = 30, WIDTH = 8 * PLANES, HEIGHT = 32, STRIDE = WIDTH + 13 };
static const float SWING_UM = 60.0f;

/* The plane where column x is sharpest. */
static int best_plane_of(int x) { return x / 8; }

/* Frame k: a fine checkerboard whose contrast peaks where k is the column's
 * best plane and fades over four planes either side. */
static void render(uint8_t *buffer, int k) {
    for (int y = 0; y < HEIGHT; y++) {
        for (int x = 0; x < WIDTH; x++) {
            int distance = abs(k - best_plane_of(x));
            int contrast = distance < 4 ? 80 - 20 * distance : 0;
            int sign = ((x + y) & 1) ? 1 : -1;
            buffer[y * STRIDE + x] = (uint8_t)(128 + sign * contrast);
        }
        for (int x = WIDTH; x < STRIDE; x++) buffer[y * STRIDE + x] = 0xEE; /* padding */
    }
}

/* Share of pixels whose k* is their column's best plane, away from the band
 * edges (the IQM of paper A Eq. 1 reaches 3 pixels: r = 1, a = 2). */
static double index_score(const AfResult *r) {
    int good = 0, total = 0;
    for (int y = 0; y < HEIGHT; y++) {
        for (int x = 3; x < WIDTH - 3; x++) {
            if (best_plane_of(x - 3) != best_plane_of(x + 3)) continue;
            total++;
            good += r->index[y * WIDTH + x] == best_plane_of(x);
        }
    }
    return total ? (double)good / total : 0.0;
}

static int check(int32_t code, const char *what) {
    if (code < 0) {
        fprintf(stderr, "%s failed (%d): %s\n", what, code, af_last_error());
        exit(1);
    }
    return code;
}

int main(void) {
    printf("allfocus %s\n", af_version());

    AfConfig config;
    check(af_config_default(&config, WIDTH, HEIGHT, AF_FORMAT_GRAY8, PLANES, SWING_UM),
          "af_config_default");
    const float d = SWING_UM / PLANES;
    config.z0_um = -d / 2; /* the focus drive reports plane centres k*d */
    config.back_pressure = AF_BLOCK;

    AfPipeline *pipeline = NULL;
    check(af_pipeline_create(&config, &pipeline), "af_pipeline_create");
    /* Results at most 500 ms after their sweep's last frame, sweeps predicted
     * later shed early (the default is two sweep periods; under AF_BLOCK, as
     * here, no bound applies: the camera stalls instead). */
    check(af_pipeline_set_max_latency_ms(pipeline, 500), "af_pipeline_set_max_latency_ms");

    uint8_t *frames = malloc((size_t)PLANES * STRIDE * HEIGHT);
    if (!frames) return 1;
    for (int k = 0; k < PLANES; k++) render(frames + (size_t)k * STRIDE * HEIGHT, k);
    const size_t len = (size_t)STRIDE * HEIGHT;

    /* Up, then down: the camera thread's loop. */
    for (int sweep = 0; sweep < 2; sweep++) {
        for (int i = 0; i < PLANES; i++) {
            int k = sweep == 0 ? i : PLANES - 1 - i;
            float z = k * d + (i % 3 - 1) * 0.1f * d; /* a little readback jitter */
            check(af_pipeline_push(pipeline, frames + (size_t)k * len, len, STRIDE, z),
                  "af_pipeline_push");
        }
    }

    /* The consumer's loop: each result's buffers are valid until the next wait. */
    for (int n = 0; n < 2; n++) {
        AfResult r;
        int32_t code = check(af_pipeline_wait(pipeline, 10000, &r), "af_pipeline_wait");
        if (code == AF_NO_RESULT) {
            fprintf(stderr, "timed out waiting for a result\n");
            return 1;
        }
        printf("sweep %llu direction %s end %u planes %u/%u index_score %.3f\n",
               (unsigned long long)r.sweep, r.direction == AF_DIRECTION_UP ? "up" : "down",
               r.end, r.planes_pushed, r.planes, index_score(&r));
    }

    check(af_pipeline_close(pipeline), "af_pipeline_close");
    AfResult r;
    printf("poll after close -> %d\n", af_pipeline_poll(pipeline, &r));

    AfStats stats;
    check(af_pipeline_stats(pipeline, &stats), "af_pipeline_stats");
    printf("frames_in=%llu stacked=%llu dropped=%llu sweeps_out=%llu\n",
           (unsigned long long)stats.frames_in, (unsigned long long)stats.frames_stacked,
           (unsigned long long)stats.dropped_frames, (unsigned long long)stats.sweeps_out);
    uint64_t shed = 0;
    check(af_pipeline_shed_sweeps(pipeline, &shed), "af_pipeline_shed_sweeps");
    printf("shed_sweeps=%llu\n", (unsigned long long)shed);

    /* Errors are codes plus a message; nothing crashes. The message is read
     * after the call (it lives until the thread's next failing call). */
    int32_t code = af_pipeline_push(NULL, frames, len, STRIDE, 0.0f);
    printf("push to a null pipeline -> %d (%s)\n", code, af_last_error());
    code = af_pipeline_push(pipeline, frames, len, STRIDE, 0.0f);
    printf("push after close -> %d (%s)\n", code, af_last_error());
    code = af_pipeline_push(pipeline, frames, len, WIDTH - 1, 0.0f);
    printf("push with a short stride -> %d (%s)\n", code, af_last_error());
    AfConfig bad = config;
    bad.width = 0;
    AfPipeline *none = NULL;
    code = af_pipeline_create(&bad, &none);
    printf("create with width 0 -> %d (%s)\n", code, af_last_error());
    /* A calibrated alignment table (`allfocus align --calibrate FRAMES --out
     * table.json`) warps each plane's frame before stacking. */
    code = af_pipeline_create_with_align_table(&config, "no-such-table.json", &none);
    printf("create with a missing align table -> %d (%s)\n", code, af_last_error());

    af_pipeline_destroy(pipeline);
    af_pipeline_destroy(NULL);
    free(frames);
    printf("done\n");
    return 0;
}
