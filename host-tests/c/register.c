/* Firmware-style C consumer of speal_register: static buffers only, no malloc.
 * Usage: register (BLOB | --default) SRC.f32 REF.f32 [REPEATS]
 *        (clouds: raw little-endian x,y,z float triples)
 * `--default` uses the model embedded in libspeal.a (feature default-model; compile with
 * -DSPEAL_WITH_DEFAULT_MODEL).
 * Prints `key=value` lines (floats as C99 hex, exact) that the Rust test compares with the
 * Rust API. With REPEATS > 0 it then registers the pair REPEATS times more and prints the
 * fastest wall-clock time of one call as `repeat_s` (the no_std-versus-std benchmark). */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "speal.h"
#ifdef SPEAL_WITH_DEFAULT_MODEL
#include "speal_default_model.h"
#endif

#define BLOB_MAX (128u * 1024u * 1024u)
#define POINTS_MAX 40000u
#define WORKSPACE_MAX (1024u * 1024u * 1024u)
#define CORR_MAX 65536u
#define COARSE_MAX 1024u
#define SKELETON_MAX 256u

static _Alignas(64) uint8_t blob[BLOB_MAX];
static _Alignas(16) uint8_t storage[64 * 1024];
static _Alignas(64) uint8_t workspace[WORKSPACE_MAX];
static float src[POINTS_MAX * 3], ref[POINTS_MAX * 3];
static float corr_ref[CORR_MAX * 3], corr_src[CORR_MAX * 3], corr_scores[CORR_MAX];
static uint32_t coarse_ref[COARSE_MAX], coarse_src[COARSE_MAX];
static float coarse_scores[COARSE_MAX];
static uint8_t coarse_kinds[COARSE_MAX];

static size_t read_file(const char *path, void *buf, size_t max) {
    FILE *f = fopen(path, "rb");
    if (!f) {
        perror(path);
        return 0;
    }
    size_t n = fread(buf, 1, max, f);
    fclose(f);
    return n;
}

int main(int argc, char **argv) {
    if (argc != 4 && argc != 5) {
        fprintf(stderr, "usage: %s (BLOB | --default) SRC REF [REPEATS]\n", argv[0]);
        return 2;
    }
    const uint8_t *model_bytes = blob;
    size_t len = 0;
    if (strcmp(argv[1], "--default") == 0) {
#ifdef SPEAL_WITH_DEFAULT_MODEL
        model_bytes = speal_default_model_data();
        len = speal_default_model_len();
#else
        fprintf(stderr, "built without the embedded default model\n");
        return 2;
#endif
    } else {
        len = read_file(argv[1], blob, BLOB_MAX);
    }
    size_t n_src = read_file(argv[2], src, sizeof src) / (3 * sizeof(float));
    size_t n_ref = read_file(argv[3], ref, sizeof ref) / (3 * sizeof(float));
    if (speal_model_storage_size() > sizeof storage) {
        return 1;
    }
    const SpealModel *model = NULL;
    int32_t rc = speal_model_open(model_bytes, len, storage, sizeof storage, &model);
    printf("open=%d\n", rc);
    if (rc != SPEAL_OK) {
        return 1;
    }
    /* Capacity: the larger cloud at every level. Halving per level is not a bound: a LiDAR
     * scan's sparse far rings keep one point per voxel at the next level too. */
    size_t n = n_src > n_ref ? n_src : n_ref;
    SpealCapacity cap = speal_capacity_for_points((uint32_t)n);
    size_t bytes = 0;
    rc = speal_workspace_bytes(model, &cap, &bytes);
    printf("workspace=%d\nworkspace_bytes=%zu\n", rc, bytes);
    if (rc != SPEAL_OK || bytes > sizeof workspace) {
        fprintf(stderr, "workspace: %zu bytes needed, %zu available\n", bytes, sizeof workspace);
        return 1;
    }

    SpealOutputs out;
    memset(&out, 0, sizeof out);
    out.corr_ref_points = corr_ref;
    out.corr_src_points = corr_src;
    out.corr_scores = corr_scores;
    out.max_correspondences = CORR_MAX;
    out.coarse_ref = coarse_ref;
    out.coarse_src = coarse_src;
    out.coarse_scores = coarse_scores;
    out.coarse_kinds = coarse_kinds;
    out.max_coarse = COARSE_MAX;
    SpealResult res;
    rc = speal_register(model, &cap, workspace, bytes, src, n_src, ref, n_ref, &out, &res);
    printf("register=%d\n", rc);
    if (rc != SPEAL_OK) {
        printf("register_error=%s\n", speal_error_describe(rc));
        return 1;
    }
    for (int i = 0; i < 16; i++) {
        printf("t%d=%a\n", i, (double)res.transform[i]);
    }
    printf("inliers=%u\nnum_correspondences=%u\nnum_coarse=%u\n", res.inliers,
           res.num_correspondences, res.num_coarse);
    double score_sum = 0.0, point_sum = 0.0;
    for (uint32_t c = 0; c < res.num_correspondences; c++) {
        score_sum += corr_scores[c];
        for (int a = 0; a < 3; a++) {
            point_sum += (double)corr_ref[3 * c + a] - (double)corr_src[3 * c + a];
        }
    }
    printf("score_sum=%a\npoint_sum=%a\n", score_sum, point_sum);
    uint64_t coarse_hash = 0;
    for (uint32_t p = 0; p < res.num_coarse; p++) {
        coarse_hash = coarse_hash * 1000003u + (uint64_t)coarse_ref[p] * 65599u + coarse_src[p] +
                      coarse_kinds[p];
    }
    printf("coarse_hash=%llu\n", (unsigned long long)coarse_hash);

    /* Bad input: typed codes, the result untouched. */
    SpealResult untouched;
    memset(&untouched, 0xab, sizeof untouched);
    printf("null=%d\n",
           speal_register(model, &cap, workspace, bytes, NULL, n_src, ref, n_ref, NULL, &untouched));
    printf("small_workspace=%d\n", speal_register(model, &cap, workspace, bytes / 2, src, n_src,
                                                  ref, n_ref, NULL, &untouched));
    float saved = src[4];
    src[4] = 0.0f / 0.0f;
    printf("nan=%d\n",
           speal_register(model, &cap, workspace, bytes, src, n_src, ref, n_ref, NULL, &untouched));
    src[4] = saved;
    out.max_correspondences = res.num_correspondences > 0 ? res.num_correspondences - 1 : 0;
    printf("short_outputs=%d\n", speal_register(model, &cap, workspace, bytes, src, n_src, ref,
                                                n_ref, &out, &untouched));
    printf("few_points=%d\n",
           speal_register(model, &cap, workspace, bytes, src, 3, ref, n_ref, NULL, &untouched));
    const uint8_t *u = (const uint8_t *)&untouched;
    int same = 1;
    for (size_t i = 0; i < sizeof untouched; i++) {
        same &= u[i] == 0xab;
    }
    printf("result_untouched=%d\n", same);

    long repeats = argc == 5 ? strtol(argv[4], NULL, 10) : 0;
    double best = -1.0;
    out.max_correspondences = CORR_MAX;
    for (long k = 0; k < repeats; k++) {
        struct timespec t0, t1;
        timespec_get(&t0, TIME_UTC);
        rc = speal_register(model, &cap, workspace, bytes, src, n_src, ref, n_ref, &out, &res);
        timespec_get(&t1, TIME_UTC);
        if (rc != SPEAL_OK) {
            return 1;
        }
        double s = (double)(t1.tv_sec - t0.tv_sec) + 1e-9 * (double)(t1.tv_nsec - t0.tv_nsec);
        best = best < 0.0 || s < best ? s : best;
    }
    if (repeats > 0) {
        printf("repeat_s=%.6f\n", best);
    }
    return 0;
}
