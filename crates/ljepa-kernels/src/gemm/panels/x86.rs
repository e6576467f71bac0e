//! The x86-64 part of the panel layout: packing a weight's rows into [K][64] panels (16 × 16
//! register transposes on AVX-512, 8 × 8 on AVX2 + FMA) and the AVX2 transpose behind
//! `panels::transpose`. Every function requires AVX-512 F (callers check `cpu::has_avx512()`)
//! unless its name ends in `_avx2` (AVX2 and FMA, `cpu::has_avx2_fma()`) or `_portable` (any CPU).

use std::arch::x86_64::*;

use super::NR;

/// `bp[kk·64 + j] = w[(c0 + j)·k + kk]` for j < cols, 0 for cols ≤ j < 64.
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn pack_panel(w: &[f32], k: usize, c0: usize, cols: usize, bp: &mut [f32]) {
    let full = k / 16 * 16;
    if cols == NR {
        for jb in (0..NR).step_by(16) {
            let src = w.as_ptr().add((c0 + jb) * k);
            for kb in (0..full).step_by(16) {
                // the 16 rows are 16 short streams the hardware does not prefetch: ask for
                // each row's line four blocks ahead
                if kb + 64 < k {
                    for r in 0..16 {
                        _mm_prefetch::<_MM_HINT_T0>(src.add(r * k + kb + 64) as *const i8);
                    }
                }
                transpose16(src.add(kb), k, bp.as_mut_ptr().add(kb * NR + jb), NR);
            }
        }
    } else {
        for kk in 0..full {
            for j in 0..NR {
                bp[kk * NR + j] = if j < cols { w[(c0 + j) * k + kk] } else { 0.0 };
            }
        }
    }
    for kk in full..k {
        for j in 0..NR {
            bp[kk * NR + j] = if j < cols { w[(c0 + j) * k + kk] } else { 0.0 };
        }
    }
}

/// `bp[kk·64 + j] = w[(c0 + j)·k + kk]` for j < cols, 0 past them: the AVX-512 packing's
/// layout (`pack_panel`), whole 8 × 8 blocks by register transposes, the rest by the portable
/// loop. Bit-equal to `pack_panel_portable` (only moves; unit test).
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn pack_panel_avx2(w: &[f32], k: usize, c0: usize, cols: usize, bp: &mut [f32]) {
    if cols < NR {
        return pack_panel_portable(w, k, c0, cols, bp);
    }
    assert!(w.len() >= (c0 + NR) * k && bp.len() >= k * NR);
    let full = k / 8 * 8;
    for jb in (0..NR).step_by(8) {
        let src = w.as_ptr().add((c0 + jb) * k);
        for kb in (0..full).step_by(8) {
            transpose8(src.add(kb), k, bp.as_mut_ptr().add(kb * NR + jb), NR);
        }
    }
    for kk in full..k {
        for j in 0..NR {
            bp[kk * NR + j] = w[(c0 + j) * k + kk];
        }
    }
}

/// As [`pack_panel`] on any CPU: `bp[kk·64 + j] = w[(c0 + j)·k + kk]`, zero past `cols`, in
/// blocks of 8 k so that each weight row is read 32 bytes at a time (the AVX2 packing's partial
/// panels, and the reference its tests compare with).
pub(crate) fn pack_panel_portable(w: &[f32], k: usize, c0: usize, cols: usize, bp: &mut [f32]) {
    for kb in (0..k).step_by(8) {
        let kend = (kb + 8).min(k);
        for j in 0..NR {
            for kk in kb..kend {
                bp[kk * NR + j] = if j < cols { w[(c0 + j) * k + kk] } else { 0.0 };
            }
        }
    }
}

/// Writes the transpose of the 16×16 block at `src` (row stride `lds`) to `dst` (row stride
/// `ldd`): dst[c][r] = src[r][c]. Three shuffle stages: pairs of rows within 128-bit lanes,
/// groups of four rows within lanes, then lanes across registers.
#[target_feature(enable = "avx512f")]
unsafe fn transpose16(src: *const f32, lds: usize, dst: *mut f32, ldd: usize) {
    let r: [__m512; 16] = std::array::from_fn(|i| _mm512_loadu_ps(src.add(i * lds)));
    let mut t = [_mm512_setzero_ps(); 16];
    for i in 0..8 {
        t[2 * i] = _mm512_unpacklo_ps(r[2 * i], r[2 * i + 1]);
        t[2 * i + 1] = _mm512_unpackhi_ps(r[2 * i], r[2 * i + 1]);
    }
    // u[4g + p], p = 0..3: rows 4g..4g+3 at the lane-local column p
    let mut u = [_mm512_setzero_ps(); 16];
    for g in 0..4 {
        let (a, b, c, d) = (t[4 * g], t[4 * g + 1], t[4 * g + 2], t[4 * g + 3]);
        u[4 * g] = _mm512_shuffle_ps::<0x44>(a, c);
        u[4 * g + 1] = _mm512_shuffle_ps::<0xEE>(a, c);
        u[4 * g + 2] = _mm512_shuffle_ps::<0x44>(b, d);
        u[4 * g + 3] = _mm512_shuffle_ps::<0xEE>(b, d);
    }
    for p in 0..4 {
        let (a, b, c, d) = (u[p], u[4 + p], u[8 + p], u[12 + p]);
        let v0 = _mm512_shuffle_f32x4::<0x88>(a, b);
        let v1 = _mm512_shuffle_f32x4::<0xDD>(a, b);
        let v2 = _mm512_shuffle_f32x4::<0x88>(c, d);
        let v3 = _mm512_shuffle_f32x4::<0xDD>(c, d);
        // output column 4·lane + p
        _mm512_storeu_ps(dst.add(p * ldd), _mm512_shuffle_f32x4::<0x88>(v0, v2));
        _mm512_storeu_ps(dst.add((4 + p) * ldd), _mm512_shuffle_f32x4::<0x88>(v1, v3));
        _mm512_storeu_ps(dst.add((8 + p) * ldd), _mm512_shuffle_f32x4::<0xDD>(v0, v2));
        _mm512_storeu_ps(
            dst.add((12 + p) * ldd),
            _mm512_shuffle_f32x4::<0xDD>(v1, v3),
        );
    }
}

/// `out[c][r] = src[r][c]` for src [rows, cols]: whole 8 × 8 blocks by [`transpose8`] (along
/// 8 source rows at a time, so the reads stream and the 8 output rows' lines are reused by the
/// next block), the ragged edges element by element. Only moves: the same values as the
/// portable transpose (unit test).
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn transpose_avx2(src: &[f32], rows: usize, cols: usize, out: &mut [f32]) {
    assert!(src.len() >= rows * cols && out.len() >= rows * cols);
    let (full_r, full_c) = (rows / 8 * 8, cols / 8 * 8);
    for r0 in (0..full_r).step_by(8) {
        for c0 in (0..full_c).step_by(8) {
            transpose8(
                src.as_ptr().add(r0 * cols + c0),
                cols,
                out.as_mut_ptr().add(c0 * rows + r0),
                rows,
            );
        }
        for r in r0..r0 + 8 {
            for c in full_c..cols {
                out[c * rows + r] = src[r * cols + c];
            }
        }
    }
    for r in full_r..rows {
        for c in 0..cols {
            out[c * rows + r] = src[r * cols + c];
        }
    }
}

/// `dst[c][r] = src[r][c]` for an 8 × 8 block (row strides `lds`, `ldd`): pairs of rows
/// interleaved, then groups of four within 128-bit lanes, then the lanes exchanged.
#[target_feature(enable = "avx2,fma")]
unsafe fn transpose8(src: *const f32, lds: usize, dst: *mut f32, ldd: usize) {
    let r: [__m256; 8] = std::array::from_fn(|i| _mm256_loadu_ps(src.add(i * lds)));
    let t: [__m256; 8] = std::array::from_fn(|i| {
        let (a, b) = (r[i / 2 * 2], r[i / 2 * 2 + 1]);
        if i % 2 == 0 {
            _mm256_unpacklo_ps(a, b)
        } else {
            _mm256_unpackhi_ps(a, b)
        }
    });
    // u[c] holds rows 0–3 of columns c (low lane) and c + 4 (high lane), u[4 + c] rows 4–7
    let u = [
        _mm256_shuffle_ps::<0x44>(t[0], t[2]),
        _mm256_shuffle_ps::<0xEE>(t[0], t[2]),
        _mm256_shuffle_ps::<0x44>(t[1], t[3]),
        _mm256_shuffle_ps::<0xEE>(t[1], t[3]),
        _mm256_shuffle_ps::<0x44>(t[4], t[6]),
        _mm256_shuffle_ps::<0xEE>(t[4], t[6]),
        _mm256_shuffle_ps::<0x44>(t[5], t[7]),
        _mm256_shuffle_ps::<0xEE>(t[5], t[7]),
    ];
    for c in 0..4 {
        _mm256_storeu_ps(
            dst.add(c * ldd),
            _mm256_permute2f128_ps::<0x20>(u[c], u[4 + c]),
        );
        _mm256_storeu_ps(
            dst.add((c + 4) * ldd),
            _mm256_permute2f128_ps::<0x31>(u[c], u[4 + c]),
        );
    }
}

#[cfg(test)]
pub(crate) fn transpose16_for_test(src: &[f32], lds: usize, dst: &mut [f32], ldd: usize) {
    assert!(src.len() >= 15 * lds + 16 && dst.len() >= 15 * ldd + 16);
    // SAFETY: the test runs only where AVX-512F is available; the slices cover the blocks.
    unsafe { transpose16(src.as_ptr(), lds, dst.as_mut_ptr(), ldd) }
}
