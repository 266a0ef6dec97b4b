//! bf16 values (the upper 16 bits of an f32) and the packings the kernels read.

/// A bf16 value as its bit pattern.
pub type Bf16 = u16;

/// Rounds to the nearest bf16, ties to even (what `vcvtne2ps2bf16` does for normal numbers).
/// A NaN stays a NaN.
#[inline]
pub fn f32_to_bf16(x: f32) -> Bf16 {
    let bits = x.to_bits();
    if x.is_nan() {
        return ((bits >> 16) | 0x40) as u16;
    }
    let round = 0x7fff + ((bits >> 16) & 1);
    (bits.wrapping_add(round) >> 16) as u16
}

/// The f32 a bf16 stands for (exact).
#[inline]
pub fn bf16_to_f32(x: Bf16) -> f32 {
    f32::from_bits(u32::from(x) << 16)
}

/// Converts the `rows × cols` f32 view `src` (leading dimension `lds`) into bf16 rows of
/// `dst` (leading dimension `ldd`, starting at column `col`). Columns past `cols` are not
/// touched.
pub fn convert_rows(
    src: &[f32],
    lds: usize,
    (rows, cols): (usize, usize),
    dst: &mut [Bf16],
    ldd: usize,
    col: usize,
) {
    for r in 0..rows {
        let s = &src[r * lds..r * lds + cols];
        let d = &mut dst[r * ldd + col..r * ldd + col + cols];
        convert_slice(s, d);
    }
}

/// `dst[i] = bf16(src[i])`.
pub fn convert_slice(src: &[f32], dst: &mut [Bf16]) {
    #[cfg(target_arch = "x86_64")]
    if crate::Kernel::Avx512Bf16.available() {
        // SAFETY: AVX-512F/BW present (checked).
        unsafe { convert_slice_avx512(src, dst) };
        return;
    }
    for (d, &s) in dst.iter_mut().zip(src) {
        *d = f32_to_bf16(s);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw")]
unsafe fn convert_slice_avx512(src: &[f32], dst: &mut [Bf16]) {
    use std::arch::x86_64::*;
    let n = src.len().min(dst.len());
    let mut i = 0;
    while i + 16 <= n {
        // SAFETY: i + 16 <= n, inside both slices.
        unsafe {
            let h = cvt16(_mm512_loadu_si512(src.as_ptr().add(i).cast()));
            _mm256_storeu_si256(dst.as_mut_ptr().add(i).cast(), h);
        }
        i += 16;
    }
    for j in i..n {
        dst[j] = f32_to_bf16(src[j]);
    }
}

/// [`f32_to_bf16`] on 16 lanes (the f32 bit patterns in `v`), bit for bit.
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx512f,avx512bw")]
fn cvt16(v: std::arch::x86_64::__m512i) -> std::arch::x86_64::__m256i {
    use std::arch::x86_64::*;
    let one = _mm512_set1_epi32(1);
    let bias = _mm512_set1_epi32(0x7fff);
    let lsb = _mm512_and_si512(_mm512_srli_epi32(v, 16), one);
    let r = _mm512_srli_epi32(_mm512_add_epi32(v, _mm512_add_epi32(bias, lsb)), 16);
    // NaNs keep a quiet NaN pattern.
    let nan = _mm512_cmp_ps_mask(_mm512_castsi512_ps(v), _mm512_castsi512_ps(v), _CMP_UNORD_Q);
    let q = _mm512_or_si512(_mm512_srli_epi32(v, 16), _mm512_set1_epi32(0x40));
    _mm512_cvtepi32_epi16(_mm512_mask_mov_epi32(r, nan, q))
}

/// Packs the f32 matrix `src` `[k, n]` (leading dimension `lds`) as the B operand
/// `[kp/2][np][2]` (see the crate docs), zero-padded to `kp × np`.
pub fn pack_pairs(
    src: &[f32],
    lds: usize,
    (k, n): (usize, usize),
    (kp, np): (usize, usize),
) -> Vec<Bf16> {
    let mut out = vec![0u16; kp * np];
    pack_pairs_into(src, lds, (k, n), np, &mut out);
    out
}

/// [`pack_pairs`] into `dst` (`kp × np` long, padding rows and columns already zero).
pub fn pack_pairs_into(
    src: &[f32],
    lds: usize,
    (k, n): (usize, usize),
    np: usize,
    dst: &mut [Bf16],
) {
    assert!(
        n <= np
            && n <= lds
            && dst.len() >= k.div_ceil(2) * np * 2
            && (k == 0 || src.len() >= (k - 1) * lds + n),
        "pack_pairs_into: views out of bounds"
    );
    #[cfg(target_arch = "x86_64")]
    if crate::Kernel::Avx512Bf16.available() {
        // SAFETY: AVX-512F/BW present (checked); bounds asserted above.
        unsafe { pack_pairs_avx512(src, lds, (k, n), np, dst) };
        return;
    }
    pack_pairs_scalar(src, lds, (k, n), np, dst);
}

/// [`pack_pairs_into`] one element at a time (the fallback; bounds as there).
fn pack_pairs_scalar(src: &[f32], lds: usize, (k, n): (usize, usize), np: usize, dst: &mut [Bf16]) {
    for r in 0..k {
        let (p, t) = (r / 2, r % 2);
        let row = &src[r * lds..r * lds + n];
        let d = &mut dst[p * np * 2..(p + 1) * np * 2];
        for (j, &v) in row.iter().enumerate() {
            d[j * 2 + t] = f32_to_bf16(v);
        }
    }
}

/// [`pack_pairs_into`]: two rows converted and interleaved 16 columns at a time.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw")]
unsafe fn pack_pairs_avx512(
    src: &[f32],
    lds: usize,
    (k, n): (usize, usize),
    np: usize,
    dst: &mut [Bf16],
) {
    use std::arch::x86_64::*;
    // Lane i of the result takes u16 i/2 of the first row (i even) or of the second (i odd).
    let idx: [u16; 32] = std::array::from_fn(|i| (i / 2 + (i % 2) * 16) as u16);
    // SAFETY: a 64-byte array.
    let idx = unsafe { _mm512_loadu_si512(idx.as_ptr().cast()) };
    for p in 0..k.div_ceil(2) {
        let r0 = &src[2 * p * lds..2 * p * lds + n];
        let r1 = (2 * p + 1 < k).then(|| &src[(2 * p + 1) * lds..(2 * p + 1) * lds + n]);
        let d = &mut dst[p * np * 2..p * np * 2 + 2 * n];
        let mut j = 0;
        while j + 16 <= n {
            // SAFETY: j + 16 <= n: inside r0, r1 (n long) and d (2n long).
            unsafe {
                let a = cvt16(_mm512_loadu_si512(r0.as_ptr().add(j).cast()));
                let b = match r1 {
                    Some(r1) => cvt16(_mm512_loadu_si512(r1.as_ptr().add(j).cast())),
                    None => _mm256_setzero_si256(),
                };
                let ab = _mm512_inserti64x4::<1>(_mm512_castsi256_si512(a), b);
                _mm512_storeu_si512(
                    d.as_mut_ptr().add(2 * j).cast(),
                    _mm512_permutexvar_epi16(idx, ab),
                );
            }
            j += 16;
        }
        for jj in j..n {
            d[2 * jj] = f32_to_bf16(r0[jj]);
            d[2 * jj + 1] = r1.map_or(0, |r1| f32_to_bf16(r1[jj]));
        }
    }
}

/// Packs the transpose of the f32 matrix `src` `[n, k]` (leading dimension `lds`) as the B
/// operand `[kp/2][np][2]`: `B[r][j] = src[j][r]`. This is a layer's `Wᵀ` from its `[out, in]`
/// weight.
pub fn pack_pairs_transposed(
    src: &[f32],
    lds: usize,
    (n, k): (usize, usize),
    (kp, np): (usize, usize),
) -> Vec<Bf16> {
    let mut out = vec![0u16; kp * np];
    pack_pairs_transposed_into(src, lds, (n, k), (kp, np), &mut out);
    out
}

/// [`pack_pairs_transposed`] into `dst` (`kp × np` long; every element is written).
pub fn pack_pairs_transposed_into(
    src: &[f32],
    lds: usize,
    (n, k): (usize, usize),
    (kp, np): (usize, usize),
    dst: &mut [Bf16],
) {
    assert!(
        kp.is_multiple_of(32)
            && np.is_multiple_of(32)
            && dst.len() >= kp * np
            && n <= np
            && k <= kp
    );
    // Row j of `src` as bf16 is column j of the u32 (pair) matrix B: B[r/2][j] =
    // pair(src[j][r], src[j][r + 1]). Rows go through a zero-padded block of 16 whose pairs are
    // transposed 16 × 16 at a time.
    let mut block = vec![0u16; 16 * kp];
    #[cfg(target_arch = "x86_64")]
    if crate::Kernel::Avx512Bf16.available() {
        for j0 in (0..np).step_by(16) {
            for i in 0..16 {
                let b = &mut block[i * kp..(i + 1) * kp];
                if j0 + i < n {
                    convert_slice(&src[(j0 + i) * lds..(j0 + i) * lds + k], &mut b[..k]);
                    b[k..].fill(0);
                } else {
                    b.fill(0);
                }
            }
            // SAFETY: AVX-512F present (checked); the block is 16 × kp, and B's rows
            // 0..kp/2 × columns j0..j0 + 16 lie inside `dst` (kp × np, np a multiple of 16).
            unsafe { transpose_block_avx512(&block, kp / 2, dst, np, j0) };
        }
        return;
    }
    pack_pairs_transposed_scalar(src, lds, (n, k), (kp, np), dst, &mut block);
}

/// [`pack_pairs_transposed_into`] one element at a time (the fallback; `block` 16 × kp).
fn pack_pairs_transposed_scalar(
    src: &[f32],
    lds: usize,
    (n, k): (usize, usize),
    (kp, np): (usize, usize),
    dst: &mut [Bf16],
    block: &mut [Bf16],
) {
    for j0 in (0..np).step_by(16) {
        for i in 0..16 {
            let b = &mut block[i * kp..(i + 1) * kp];
            b.fill(0);
            if j0 + i < n {
                for (d, &v) in b[..k]
                    .iter_mut()
                    .zip(&src[(j0 + i) * lds..(j0 + i) * lds + k])
                {
                    *d = f32_to_bf16(v);
                }
            }
        }
        for i in 0..16 {
            for p in 0..kp / 2 {
                dst[(p * np + j0 + i) * 2] = block[i * kp + 2 * p];
                dst[(p * np + j0 + i) * 2 + 1] = block[i * kp + 2 * p + 1];
            }
        }
    }
}

/// Transposes the u32 (bf16-pair) block `src` `[16, c]` (`c` a multiple of 16) into columns
/// `j0..j0 + 16` of the u32 matrix `dst` `[c, ld]`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn transpose_block_avx512(src: &[Bf16], c: usize, dst: &mut [Bf16], ld: usize, j0: usize) {
    use std::arch::x86_64::*;
    assert!(
        src.len() >= 32 * c
            && c.is_multiple_of(16)
            && j0 + 16 <= ld
            && (c == 0 || dst.len() >= 2 * ((c - 1) * ld + j0 + 16))
    );
    let (sp, dp) = (src.as_ptr().cast::<f32>(), dst.as_mut_ptr().cast::<f32>());
    for c0 in (0..c).step_by(16) {
        let mut blk = [_mm512_setzero_ps(); 16];
        // SAFETY: rows 0..16 × pair columns c0..c0 + 16 of `src` and rows c0..c0 + 16 ×
        // columns j0..j0 + 16 of `dst` lie inside them (asserted); unaligned loads and stores.
        unsafe {
            for (i, v) in blk.iter_mut().enumerate() {
                *v = _mm512_loadu_ps(sp.add(i * c + c0));
            }
            crate::vmath::avx512::transpose16(&mut blk);
            for (j, v) in blk.iter().enumerate() {
                _mm512_storeu_ps(dp.add((c0 + j) * ld + j0), *v);
            }
        }
    }
}

/// Interleaves pairs of rows of the bf16 matrix `src` `[k, n]` (leading dimension `lds`,
/// starting at column `col`) into the B layout `[k/2][n][2]` (`k` even).
pub fn interleave_rows(
    src: &[Bf16],
    lds: usize,
    col: usize,
    (k, n): (usize, usize),
    dst: &mut [Bf16],
) {
    #[cfg(target_arch = "x86_64")]
    if n.is_multiple_of(32) && crate::Kernel::Avx512Bf16.available() {
        // SAFETY: AVX-512BW present (checked); the views are bounds-checked inside.
        unsafe { interleave_rows_avx512(src, lds, col, (k, n), dst) };
        return;
    }
    for p in 0..k / 2 {
        let r0 = &src[2 * p * lds + col..2 * p * lds + col + n];
        let r1 = &src[(2 * p + 1) * lds + col..(2 * p + 1) * lds + col + n];
        let d = &mut dst[p * n * 2..(p + 1) * n * 2];
        for j in 0..n {
            d[2 * j] = r0[j];
            d[2 * j + 1] = r1[j];
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw")]
unsafe fn interleave_rows_avx512(
    src: &[Bf16],
    lds: usize,
    col: usize,
    (k, n): (usize, usize),
    dst: &mut [Bf16],
) {
    use std::arch::x86_64::*;
    let lo_idx: [u16; 32] = std::array::from_fn(|i| (i / 2 + (i % 2) * 32) as u16);
    let hi_idx: [u16; 32] = std::array::from_fn(|i| (16 + i / 2 + (i % 2) * 32) as u16);
    // SAFETY: 64-byte arrays.
    let (lo, hi) = unsafe {
        (
            _mm512_loadu_si512(lo_idx.as_ptr().cast()),
            _mm512_loadu_si512(hi_idx.as_ptr().cast()),
        )
    };
    for p in 0..k / 2 {
        let r0 = &src[2 * p * lds + col..2 * p * lds + col + n];
        let r1 = &src[(2 * p + 1) * lds + col..(2 * p + 1) * lds + col + n];
        let d = &mut dst[p * n * 2..(p + 1) * n * 2];
        for j in (0..n).step_by(32) {
            // SAFETY: j + 32 <= n (n % 32 == 0): inside r0, r1 and d (2n long).
            unsafe {
                let a = _mm512_loadu_si512(r0.as_ptr().add(j).cast());
                let b = _mm512_loadu_si512(r1.as_ptr().add(j).cast());
                _mm512_storeu_si512(
                    d.as_mut_ptr().add(2 * j).cast(),
                    _mm512_permutex2var_epi16(a, lo, b),
                );
                _mm512_storeu_si512(
                    d.as_mut_ptr().add(2 * j + 32).cast(),
                    _mm512_permutex2var_epi16(a, hi, b),
                );
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The fallback packings give the same bits as the public (on AVX-512 machines, vector)
    /// ones, so the tests of the public functions against their definitions cover both.
    #[test]
    fn scalar_packings_equal_the_dispatched_ones() {
        for (k, n) in [(6usize, 5usize), (37, 70), (64, 48), (1, 16), (33, 1)] {
            let (kp, np) = (k.next_multiple_of(32), n.next_multiple_of(32));
            let w: Vec<f32> = (0..k * n)
                .map(|i| ((i * 37 % 101) as f32 - 50.0) / 7.0)
                .collect();
            let mut a = vec![0u16; kp * np];
            let mut b = vec![0u16; kp * np];
            pack_pairs_into(&w, n, (k, n), np, &mut a);
            pack_pairs_scalar(&w, n, (k, n), np, &mut b);
            assert_eq!(a, b, "pack_pairs {k}×{n}");
            // The transpose of the same buffer read as [k, n] rows: n = rows, k = columns.
            let (tkp, tnp) = (n.next_multiple_of(32), k.next_multiple_of(32));
            let mut ta = vec![7u16; tkp * tnp];
            let mut tb = vec![9u16; tkp * tnp];
            pack_pairs_transposed_into(&w, n, (k, n), (tkp, tnp), &mut ta);
            let mut block = vec![0u16; 16 * tkp];
            pack_pairs_transposed_scalar(&w, n, (k, n), (tkp, tnp), &mut tb, &mut block);
            assert_eq!(ta, tb, "pack_pairs_transposed {k}×{n}");
        }
    }
}
