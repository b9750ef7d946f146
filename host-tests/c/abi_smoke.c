/* Firmware-style C consumer of the speal-core C ABI: static buffers only, no malloc.
 * Usage: abi_smoke BLOB_PATH
 * Prints `key=value` lines that the Rust test compares with the Rust API. */
#include <stdio.h>
#include <string.h>

#include "speal.h"

#define BLOB_MAX (8u * 1024u * 1024u)
#define CORRUPT_MAX (BLOB_MAX + 64u)

static _Alignas(64) uint8_t blob[BLOB_MAX];
static _Alignas(64) uint8_t corrupt[CORRUPT_MAX];
static _Alignas(16) uint8_t storage[64 * 1024];

int main(int argc, char **argv) {
    if (argc != 2) {
        fprintf(stderr, "usage: %s BLOB\n", argv[0]);
        return 2;
    }
    FILE *f = fopen(argv[1], "rb");
    if (!f) {
        perror(argv[1]);
        return 2;
    }
    size_t len = fread(blob, 1, BLOB_MAX, f);
    fclose(f);

    size_t need = speal_model_storage_size();
    size_t align = speal_model_storage_align();
    printf("storage_size=%zu\nstorage_align=%zu\n", need, align);
    if (need > sizeof storage || 16 % align != 0) {
        fprintf(stderr, "storage buffer too small\n");
        return 1;
    }

    const SpealModel *model = NULL;
    int32_t rc = speal_model_open(blob, len, storage, sizeof storage, &model);
    printf("open=%d\n", rc);
    if (rc != SPEAL_OK) {
        printf("open_error=%s\n", speal_error_describe(rc));
        return 1;
    }
    SpealModelInfo info;
    rc = speal_model_info(model, &info);
    printf("info=%d\nnum_stages=%u\nnum_skeleton=%u\ncoarse_channels=%u\ntensor_count=%u\n"
           "parameter_count=%llu\n",
           rc, info.num_stages, info.num_skeleton, info.coarse_channels, info.tensor_count,
           (unsigned long long)info.parameter_count);

    SpealCapacity cap = speal_capacity_for_points(20000);
    size_t ws = 0;
    rc = speal_workspace_bytes(model, &cap, &ws);
    printf("workspace=%d\nworkspace_bytes=%zu\n", rc, ws);
    cap.level_points[2] = 30000; /* above the previous level: invalid */
    rc = speal_workspace_bytes(model, &cap, &ws);
    printf("bad_capacity=%d\n", rc);

    /* Corruptions: one flipped payload bit, truncation, bad magic, small storage, nulls. */
    memcpy(corrupt, blob, len);
    corrupt[len - 1] ^= 0x10;
    const SpealModel *m2 = NULL;
    printf("flipped=%d\n", speal_model_open(corrupt, len, storage, sizeof storage, &m2));
    printf("truncated=%d\n", speal_model_open(blob, 10, storage, sizeof storage, &m2));
    memcpy(corrupt, blob, len);
    corrupt[1] = 'X';
    printf("magic=%d\n", speal_model_open(corrupt, len, storage, sizeof storage, &m2));
    memcpy(corrupt + 1, blob, len); /* a valid blob at an odd address */
    printf("misaligned=%d\n", speal_model_open(corrupt + 1, len, storage, sizeof storage, &m2));
    printf("small_storage=%d\n", speal_model_open(blob, len, storage, 8, &m2));
    printf("null=%d\n", speal_model_open(NULL, len, storage, sizeof storage, &m2));
    printf("m2_untouched=%d\n", m2 == NULL);

    static const int32_t codes[] = {SPEAL_OK, SPEAL_ERR_CRC_MISMATCH, SPEAL_ERR_CAPACITY_EXCEEDED,
                                    SPEAL_ERR_NULL_ARGUMENT, 9999};
    for (size_t i = 0; i < sizeof codes / sizeof codes[0]; i++) {
        printf("describe_%d=%s\n", codes[i], speal_error_describe(codes[i]));
    }
    return 0;
}
