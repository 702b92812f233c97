/* Time to fault in 16 MiB of anonymous memory, 2 MiB at a time, in 4 KiB
 * pages or (with any argument) in transparent huge pages (MADV_HUGEPAGE).
 * docs/performance.md, "The allocator": the cost of first touches on this VM.
 *
 *   cc -O2 -o /tmp/thp_probe scripts/thp_probe.c
 *   /tmp/thp_probe; /tmp/thp_probe huge
 */
#include <stdint.h>
#include <stdio.h>
#include <sys/mman.h>
#include <time.h>

static double now_ms(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return t.tv_sec * 1e3 + t.tv_nsec / 1e6;
}

int main(int argc, char **argv) {
    const size_t huge = 2u << 20, n = 16u << 20;
    char *map = mmap(0, n + huge, PROT_READ | PROT_WRITE, MAP_PRIVATE | MAP_ANONYMOUS, -1, 0);
    if (map == MAP_FAILED) {
        perror("mmap");
        return 1;
    }
    char *p = (char *)(((uintptr_t)map + huge - 1) & ~(uintptr_t)(huge - 1));
    if (argc > 1 && madvise(p, n, MADV_HUGEPAGE) != 0) {
        perror("madvise");
        return 1;
    }
    double t0 = now_ms();
    for (size_t i = 0; i < n / huge; i++) {
        double t = now_ms();
        for (size_t j = i * huge; j < (i + 1) * huge; j += 4096) p[j] = 1;
        printf("%.3f ", now_ms() - t);
    }
    printf(" ms per 2 MiB; total %.3f ms (%s pages)\n", now_ms() - t0, argc > 1 ? "huge" : "4 KiB");
    return 0;
}
