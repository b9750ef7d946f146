/* C firmware: registers the 3DMatch redkitchen pair (voxelised at 8 cm, in flash) with
 * speal-micro (blob in flash) through speal.h and the thumbv7em libspeal.a, in a static arena
 * sized at compile time (micro_model.h, written by `speal info --c-header`); prints the
 * transform, the inlier count, the SysTick cycles and guest instructions of every stage and
 * the stack used, and exits through semihosting with status 0 only when the transform and the
 * inlier count equal the host's golden (data/expected.bin) bit for bit. */
#include <stddef.h>
#include <stdint.h>

#include "micro_model.h"
#include "semihosting.h"
#include "speal.h"

extern const uint8_t micro_blob[], micro_blob_end[];
extern const float ref_points[], ref_points_end[], src_points[], src_points_end[];
extern const uint32_t expected_bits[17];
extern uint32_t _ebss, _stack_top;

static _Alignas(64) uint8_t arena[SPEAL_WORKSPACE_BYTES] __attribute__((section(".arena")));
static _Alignas(16) uint8_t model_storage[64 * 1024];

#define SYST_CSR (*(volatile uint32_t *)0xE000E010u)
#define SYST_RVR (*(volatile uint32_t *)0xE000E014u)
#define SYST_CVR (*(volatile uint32_t *)0xE000E018u)
#define RELOAD 0x00FFFFFFu
#define PAINT 0x5EA15EA1u
#define STAGES 6

static const char *const stage_names[STAGES] = {"pyramid",     "backbone", "skeleton",
                                                "transformer", "matching", "registration"};

/* SysTick cycles since start. */
static uint64_t now(void) {
    for (;;) {
        uint32_t w = systick_wraps;
        uint32_t current = SYST_CVR;
        if (systick_wraps == w) return (uint64_t)w * (RELOAD + 1u) + (RELOAD - current);
    }
}

static void put_u64(uint64_t v, int width) {
    char buf[24];
    int n = 0;
    do {
        buf[n++] = (char)('0' + v % 10);
        v /= 10;
    } while (v);
    char out[32];
    int k = 0;
    for (int pad = width - n; pad > 0; pad--) out[k++] = ' ';
    while (n) out[k++] = buf[--n];
    out[k] = 0;
    sh_write(out);
}

static void put_hex(uint32_t v) {
    char out[11] = "0x";
    for (int i = 0; i < 8; i++) out[2 + i] = "0123456789abcdef"[(v >> (28 - 4 * i)) & 15];
    out[10] = 0;
    sh_write(out);
}

/* A float as [-]I.FFFFFFFFF (nine decimals, rounded). */
static void put_f32(float x) {
    double v = x;
    if (v < 0) {
        sh_write("-");
        v = -v;
    } else {
        sh_write(" ");
    }
    uint64_t scaled = (uint64_t)(v * 1e9 + 0.5);
    put_u64(scaled / 1000000000u, 0);
    char frac[11];
    uint64_t f = scaled % 1000000000u;
    frac[0] = '.';
    for (int i = 9; i >= 1; i--) {
        frac[i] = (char)('0' + f % 10);
        f /= 10;
    }
    frac[10] = 0;
    sh_write(frac);
}

static uint64_t marks[STAGES + 1];
static uint32_t stages_done;

static void on_stage(void *context, uint32_t stage) {
    (void)context;
    if (stage < STAGES) {
        marks[stage + 1] = now();
        stages_done = stage + 1;
    }
}

int main(void) {
    SYST_RVR = RELOAD;
    SYST_CVR = 0;
    SYST_CSR = 7; /* processor clock, interrupt, enable */
    while (SYST_CVR == 0) {
    }

    /* Calibration: 2^21 guest instructions (subs, bne) in SysTick cycles. */
    uint32_t n = 1u << 20;
    uint64_t t0 = now();
    __asm__ volatile("1: subs %0, %0, #1\n\tbne 1b" : "+r"(n));
    uint64_t ticks = now() - t0;
    double per_tick = (double)(2u << 20) / (double)ticks;
    sh_write("calibration: ");
    put_u64(2u << 20, 0);
    sh_write(" instructions in ");
    put_u64(ticks, 0);
    sh_write(" SysTick cycles\n");

    if (speal_model_storage_size() > sizeof model_storage ||
        speal_model_storage_align() > 16) {
        sh_write("model storage too small: ");
        put_u64(speal_model_storage_size(), 0);
        sh_write(" bytes needed\n");
        return 1;
    }
    const SpealModel *model = NULL;
    size_t blob_len = (size_t)(micro_blob_end - micro_blob);
    int32_t rc = speal_model_open(micro_blob, blob_len, model_storage, sizeof model_storage, &model);
    if (rc != SPEAL_OK) {
        sh_write("model: ");
        sh_write(speal_error_describe(rc));
        sh_write("\n");
        return 1;
    }
    SpealCapacity cap = speal_capacity_for_points(SPEAL_CAPACITY_POINTS);
    cap.level_points[1] = SPEAL_CAPACITY_LEVEL1_POINTS;
    cap.level_points[2] = SPEAL_CAPACITY_LEVEL2_POINTS;
    cap.level_points[3] = SPEAL_CAPACITY_LEVEL3_POINTS;
    cap.skeleton = SPEAL_CAPACITY_SKELETON;
    size_t need = 0;
    rc = speal_workspace_bytes(model, &cap, &need);
    if (rc != SPEAL_OK || need != SPEAL_WORKSPACE_BYTES) {
        sh_write("workspace: the model does not need the bytes micro_model.h says\n");
        return 1;
    }
    size_t n_ref = (size_t)(ref_points_end - ref_points) / 3;
    size_t n_src = (size_t)(src_points_end - src_points) / 3;
    sh_write("blob ");
    put_u64(blob_len, 0);
    sh_write(" bytes, arena ");
    put_u64(sizeof arena, 0);
    sh_write(" bytes, ref ");
    put_u64(n_ref, 0);
    sh_write(" points, src ");
    put_u64(n_src, 0);
    sh_write(" points\n");

    /* Paint the free stack (from the end of .bss to 256 bytes below this frame). */
    uint32_t sp;
    __asm__ volatile("mov %0, sp" : "=r"(sp));
    for (uint32_t *p = &_ebss; (uint32_t)p + 256 < sp; p++) *(volatile uint32_t *)p = PAINT;

    SpealResult result;
    marks[0] = now();
    rc = speal_register_staged(model, &cap, arena, sizeof arena, src_points, n_src, ref_points,
                               n_ref, NULL, &result, on_stage, NULL);
    uint32_t *low = &_ebss;
    while (low < &_stack_top && *(volatile uint32_t *)low == PAINT) low++;
    uint32_t stack = (uint32_t)((uintptr_t)&_stack_top - (uintptr_t)low);
    if (rc != SPEAL_OK) {
        sh_write("register: ");
        sh_write(speal_error_describe(rc));
        sh_write("\n");
        return 1;
    }
    uint64_t total = 0;
    for (int i = 0; i < STAGES; i++) {
        uint64_t cycles = marks[i + 1] - marks[i];
        total += cycles;
        sh_write("stage ");
        sh_write(stage_names[i]);
        for (int pad = 13 - (int)__builtin_strlen(stage_names[i]); pad > 0; pad--) sh_write(" ");
        sh_write("cycles ");
        put_u64(cycles, 12);
        sh_write(" instructions ");
        put_u64((uint64_t)((double)cycles * per_tick), 13);
        sh_write("\n");
    }
    sh_write("total              cycles ");
    put_u64(total, 12);
    sh_write(" instructions ");
    put_u64((uint64_t)((double)total * per_tick), 13);
    sh_write("\nstack ");
    put_u64(stack, 0);
    sh_write(" bytes (budget ");
    put_u64(SPEAL_STACK_BUDGET, 0);
    sh_write(")\n");
    uint32_t bits[17];
    for (int r = 0; r < 4; r++) {
        sh_write("transform [");
        for (int c = 0; c < 4; c++) {
            float v = result.transform[4 * r + c];
            __builtin_memcpy(&bits[4 * r + c], &v, 4);
            put_f32(v);
            sh_write(c < 3 ? " " : "]\n");
        }
    }
    bits[16] = result.inliers;
    sh_write("inliers ");
    put_u64(result.inliers, 0);
    sh_write("\n");
    int same = 1;
    for (int i = 0; i < 17; i++) {
        if (bits[i] != expected_bits[i]) {
            if (same) sh_write("bit-identical to the host golden: NO\n");
            same = 0;
            sh_write("  word ");
            put_u64((uint64_t)i, 0);
            sh_write(": got ");
            put_hex(bits[i]);
            sh_write(" expected ");
            put_hex(expected_bits[i]);
            sh_write("\n");
        }
    }
    if (same) sh_write("bit-identical to the host golden: yes\n");
    return same && stages_done == STAGES && stack <= SPEAL_STACK_BUDGET ? 0 : 1;
}
