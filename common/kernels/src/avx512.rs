//! The AVX-512-BF16 kernel: `vdpbf16ps` on 8 × 32 register blocks (16 accumulators).

use crate::Bf16;

/// See [`crate::gemm_bf16`]; dimensions multiples of 32, bounds checked by the caller.
///
/// # Safety
/// The CPU has AVX-512F and AVX-512-BF16; the views are in bounds.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn gemm(
    m: usize,
    n: usize,
    k: usize,
    a: &[Bf16],
    lda: usize,
    b: &[Bf16],
    c: &mut [f32],
    ldc: usize,
    accumulate: bool,
    stripe: &mut dyn FnMut(&mut [f32], usize),
) {
    use std::arch::x86_64::*;
    const R: usize = 8;
    let kp = k / 2;
    for i0 in (0..m).step_by(32) {
        for r0 in (i0..i0 + 32).step_by(R) {
            for j0 in (0..n).step_by(32) {
                // SAFETY: rows r0..r0+8 × columns j0..j0+32 of C, rows r0..r0+8 × k of A
                // and pair rows 0..k/2 × columns j0..j0+32 of B are in bounds (caller).
                unsafe {
                    let mut acc = [[_mm512_setzero_ps(); 2]; R];
                    let cp = c.as_mut_ptr().add(r0 * ldc + j0);
                    if accumulate {
                        for (r, row) in acc.iter_mut().enumerate() {
                            row[0] = _mm512_loadu_ps(cp.add(r * ldc));
                            row[1] = _mm512_loadu_ps(cp.add(r * ldc + 16));
                        }
                    }
                    let ap = a.as_ptr().add(r0 * lda);
                    let bp = b.as_ptr().add(j0 * 2);
                    for p in 0..kp {
                        let b0: __m512bh =
                            std::mem::transmute(_mm512_loadu_si512(bp.add(p * n * 2).cast()));
                        let b1: __m512bh =
                            std::mem::transmute(_mm512_loadu_si512(bp.add(p * n * 2 + 32).cast()));
                        for (r, row) in acc.iter_mut().enumerate() {
                            let pair = ap.add(r * lda + 2 * p).cast::<i32>().read_unaligned();
                            let av: __m512bh = std::mem::transmute(_mm512_set1_epi32(pair));
                            row[0] = _mm512_dpbf16_ps(row[0], av, b0);
                            row[1] = _mm512_dpbf16_ps(row[1], av, b1);
                        }
                    }
                    for (r, row) in acc.iter().enumerate() {
                        _mm512_storeu_ps(cp.add(r * ldc), row[0]);
                        _mm512_storeu_ps(cp.add(r * ldc + 16), row[1]);
                    }
                }
            }
        }
        let start = i0 * ldc;
        let end = (start + 31 * ldc + n).min(c.len());
        stripe(&mut c[start..end], i0);
    }
}
