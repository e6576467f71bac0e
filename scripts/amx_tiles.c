/* The AMX tile unit (AMX-TILE and AMX-BF16, palette 1) for scripts/isa_emulation.py --amx.
 *
 * Why: the Bochs build the script runs has no AMX, so the kernels' tile code (amx.rs of the
 * kernel crate) would never run on a CPU without tiles. The script catches each tile
 * instruction's #UD, decodes it, checks its memory rows against the guest's page tables, and
 * calls one function here; the tile registers and their configuration live here, in this
 * process (the guest's memory is this process's memory at the same addresses).
 *
 * Semantics as Intel's Software Developer's Manual, vol. 2 (LDTILECFG, STTILECFG, TILERELEASE,
 * TILEZERO, TILELOADD / TILELOADDT1, TILESTORED, TDPBF16PS) and the palette-1 limits of CPUID
 * leaf 0x1D: 8 tiles of at most 16 rows x 64 bytes. TDPBF16PS as the manual's pseudocode: for
 * each output, for each k pair in order, the even product then the odd one added in f32 with
 * round-to-nearest-even; bf16 inputs and the accumulator read subnormals as zero, and each sum
 * is flushed to zero when subnormal (the instruction ignores MXCSR). Products of two bf16 are
 * exact in f32, so each step is one rounding. (That is the manual's order; what a given CPU's
 * tile unit does inside one instruction is not specified beyond it, which is why the script
 * holds the AMX kernel to tolerances, never to bits.)
 *
 * Return codes: 0 done, 6 #UD, 13 #GP (what the instruction raises on a CPU). Built without
 * fast-math and without FMA contraction (the script passes -ffp-contract=off).
 */
#include <math.h>
#include <stdint.h>
#include <string.h>

enum { TILES = 8, MAX_ROWS = 16, MAX_COLSB = 64, UD = 6, GP = 13 };

static struct {
    int configured;
    /* where an interrupted TILELOADD / TILESTORED resumes (byte 1 of the configuration);
     * every tile instruction that completes sets it back to 0 */
    uint8_t start_row;
    uint8_t config[64];
    uint8_t rows[TILES];
    uint16_t colsb[TILES];
    uint8_t data[TILES][MAX_ROWS][MAX_COLSB];
} unit;

/* TILERELEASE, and LDTILECFG of palette 0: the init state (nothing configured, tiles zero). */
int amx_tilerelease(void) {
    memset(&unit, 0, sizeof unit);
    return 0;
}

int amx_ldtilecfg(const uint8_t *m) {
    if (m[0] == 0)
        return amx_tilerelease();
    if (m[0] != 1)
        return GP; /* palettes beyond 1 do not exist */
    for (int i = 2; i < 16; i++)
        if (m[i])
            return GP; /* reserved bytes */
    uint8_t rows[TILES];
    uint16_t colsb[TILES];
    for (int t = 0; t < 16; t++) {
        uint16_t c = (uint16_t)(m[16 + 2 * t] | m[17 + 2 * t] << 8);
        uint8_t r = m[48 + t];
        if (t >= TILES) {
            if (c || r)
                return GP; /* palette 1 names 8 tiles */
            continue;
        }
        if (r > MAX_ROWS || c > MAX_COLSB || (r == 0) != (c == 0))
            return GP;
        rows[t] = r;
        colsb[t] = c;
    }
    memset(&unit, 0, sizeof unit);
    memcpy(unit.config, m, 64);
    memcpy(unit.rows, rows, sizeof rows);
    memcpy(unit.colsb, colsb, sizeof colsb);
    unit.start_row = m[1];
    unit.configured = 1;
    return 0;
}

/* STTILECFG: the configuration, or 64 zero bytes in the init state. */
int amx_sttilecfg(uint8_t *m) {
    if (unit.configured) {
        memcpy(m, unit.config, 64);
        m[1] = unit.start_row;
    }
    else
        memset(m, 0, 64);
    return 0;
}

static int usable(int t) {
    return unit.configured && t >= 0 && t < TILES && unit.rows[t] != 0;
}

/* The tile's geometry, for the script's check of the memory rows: rows << 8 | colsb, or -1
 * where the instruction would raise #UD (not configured, or the tile unused). */
int amx_geometry(int t) {
    return usable(t) ? unit.rows[t] << 8 | unit.colsb[t] : -1;
}

int amx_tilezero(int t) {
    if (!usable(t))
        return UD;
    memset(unit.data[t], 0, sizeof unit.data[t]);
    unit.start_row = 0;
    return 0;
}

/* TILELOADD: rows[t] rows of colsb[t] bytes from `start`, `stride` bytes apart; the rest of
 * each row and the rows past rows[t] become zero. */
int amx_tileloadd(int t, uint64_t start, int64_t stride) {
    if (!usable(t))
        return UD;
    if (unit.start_row == 0)
        memset(unit.data[t], 0, sizeof unit.data[t]);
    for (int r = unit.start_row; r < unit.rows[t]; r++)
        memcpy(unit.data[t][r], (const void *)(uintptr_t)(start + (uint64_t)(r * stride)), unit.colsb[t]);
    unit.start_row = 0;
    return 0;
}

int amx_tilestored(int t, uint64_t start, int64_t stride) {
    if (!usable(t))
        return UD;
    for (int r = unit.start_row; r < unit.rows[t]; r++)
        memcpy((void *)(uintptr_t)(start + (uint64_t)(r * stride)), unit.data[t][r], unit.colsb[t]);
    unit.start_row = 0;
    return 0;
}

/* bf16 -> f32, a subnormal read as (signed) zero */
static float from_bf16(uint16_t h) {
    uint32_t bits = (uint32_t)h << 16;
    if ((bits & 0x7F800000u) == 0)
        bits &= 0x80000000u;
    float f;
    memcpy(&f, &bits, 4);
    return f;
}

static float flush(float x) {
    return fabsf(x) < 1.17549435e-38f ? copysignf(0.0f, x) : x;
}

/* TDPBF16PS dst, a, b: dst[m][n] += sum over k of a[m][k] * b[k/2][n][k%2] (b in pairs). */
int amx_tdpbf16ps(int d, int a, int b) {
    if (!usable(d) || !usable(a) || !usable(b) || d == a || d == b || a == b)
        return UD;
    int m_rows = unit.rows[d], n_cols = unit.colsb[d] / 4, k_pairs = unit.colsb[a] / 4;
    if (unit.colsb[d] % 4 || unit.colsb[a] % 4 || unit.rows[a] != m_rows ||
        unit.rows[b] != k_pairs || unit.colsb[b] != unit.colsb[d])
        return UD;
    for (int m = 0; m < m_rows; m++) {
        const uint16_t *arow = (const uint16_t *)unit.data[a][m];
        float *acc = (float *)unit.data[d][m];
        for (int n = 0; n < n_cols; n++)
            acc[n] = flush(acc[n]);
        for (int k = 0; k < k_pairs; k++) {
            const uint16_t *brow = (const uint16_t *)unit.data[b][k];
            float a0 = from_bf16(arow[2 * k]), a1 = from_bf16(arow[2 * k + 1]);
            for (int n = 0; n < n_cols; n++) {
                float s = flush(acc[n] + a0 * from_bf16(brow[2 * n]));
                acc[n] = flush(s + a1 * from_bf16(brow[2 * n + 1]));
            }
        }
        /* the bytes past colsb are zero (a tile row is written whole) */
        memset(unit.data[d][m] + unit.colsb[d], 0, MAX_COLSB - unit.colsb[d]);
    }
    for (int m = m_rows; m < MAX_ROWS; m++)
        memset(unit.data[d][m], 0, MAX_COLSB);
    unit.start_row = 0;
    return 0;
}
