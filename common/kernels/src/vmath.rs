//! Row operations around the matrix products: bias + SiLU forward, SiLU's derivative, bias
//! gradients and conversion to bf16. Each has an AVX-512 version (σ from a degree-5
//! polynomial 2ˣ and a refined reciprocal, about 2·10⁻⁷ relative) and a scalar one;
//! `Kernel::simd` picks.

use crate::{f32_to_bf16, Bf16, Kernel};

#[inline]
fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// The output layer's row: `c += bias`.
pub fn bias_row(c: &mut [f32], bias: &[f32]) {
    for (v, b) in c.iter_mut().zip(bias) {
        *v += b;
    }
}

/// Rows of a product that feed the next layer.
pub const STRIPE: usize = 32;

/// The forward epilogue of an activated layer on a stripe of [`STRIPE`] rows: for each row
/// `r` and column `j < n`, with `z = c[r][j] + bias[j]` and `s = σ(z)`, writes SiLU's
/// derivative `s·(1 + z·(1 − s))` to `dsilu[r][j]` and `z·s` as bf16 to `post[r][col + j]`.
/// Leading dimensions `ldc`, `ldd`, `ldp`.
#[allow(clippy::too_many_arguments)]
pub fn silu_forward_stripe(
    kernel: Kernel,
    c: &[f32],
    ldc: usize,
    bias: &[f32],
    dsilu: &mut [f32],
    ldd: usize,
    post: &mut [Bf16],
    ldp: usize,
    col: usize,
) {
    let n = bias.len();
    assert!(
        c.len() >= (STRIPE - 1) * ldc + n
            && dsilu.len() >= (STRIPE - 1) * ldd + n
            && post.len() >= (STRIPE - 1) * ldp + col + n,
        "silu_forward_stripe: views out of bounds"
    );
    #[cfg(target_arch = "x86_64")]
    if kernel.simd() {
        // SAFETY: `simd` kernels imply AVX-512F/DQ/BW/BF16 (detected); bounds asserted above.
        unsafe { avx512::silu_forward_stripe(c, ldc, bias, dsilu, ldd, post, ldp, col) };
        return;
    }
    let _ = kernel;
    for r in 0..STRIPE {
        for j in 0..n {
            let (z, s) = silu_parts(c[r * ldc + j] + bias[j]);
            dsilu[r * ldd + j] = s * (1.0 + z * (1.0 - s));
            post[r * ldp + col + j] = f32_to_bf16(z * s);
        }
    }
}

/// `(z, σ(z))`.
#[inline]
fn silu_parts(z: f32) -> (f32, f32) {
    (z, sigmoid(z))
}

/// The backward step of a layer on a stripe of [`STRIPE`] rows `r0..r0 + 32` of `rows`:
/// `dz = g ⊙ dsilu` (just `g` without an activation) as bf16 rows into `dz` and as bf16
/// columns into `dzt` (`[n, rows]`, leading dimension `rows`);
/// `bias_grad += Σ_r dz[r]`. `n` (a multiple of 16) columns; leading dimension `ld` for `g`,
/// `dsilu` and `dz`.
#[allow(clippy::too_many_arguments)]
pub fn dz_stripe(
    kernel: Kernel,
    g: &[f32],
    dsilu: Option<&[f32]>,
    ld: usize,
    n: usize,
    bias_grad: &mut [f32],
    dz: &mut [Bf16],
    dzt: &mut [Bf16],
    (r0, rows): (usize, usize),
) {
    assert!(
        n.is_multiple_of(16) && bias_grad.len() >= n,
        "dz_stripe: {n} columns"
    );
    #[cfg(target_arch = "x86_64")]
    if kernel.simd() {
        // SAFETY: `simd` kernels imply AVX-512F/BW (detected); bounds asserted inside.
        unsafe { avx512::dz_stripe(g, dsilu, ld, n, bias_grad, dz, dzt, (r0, rows)) };
        return;
    }
    let _ = kernel;
    for r in 0..STRIPE {
        for j in 0..n {
            let mut v = g[r * ld + j];
            if let Some(d) = dsilu {
                v *= d[r * ld + j];
            }
            bias_grad[j] += v;
            let b = f32_to_bf16(v);
            dz[r * ld + j] = b;
            dzt[j * rows + r0 + r] = b;
        }
    }
}

#[cfg(target_arch = "x86_64")]
pub(crate) mod avx512 {
    use std::arch::x86_64::*;

    use crate::{f32_to_bf16, Bf16};

    /// σ(z) to about 2·10⁻⁷ relative (as accurate as f32's own `exp`-based σ to within a few
    /// units of its last place): σ(z) = 1/(1 + 2ᵗ) with t = −z·log₂e, 2ᵗ = 2^⌊t⌋·q(t − ⌊t⌋)
    /// (`vreduceps` gives the fraction, `vscalefps` applies the floor), q a degree-5 minimax
    /// fit of 2^f on [0, 1) (7.5·10⁻⁸ relative), and a 14-bit reciprocal refined by one
    /// Newton step. t is capped at 125, so 1 + 2ᵗ stays finite and σ(z) for z below about −87
    /// is 2⁻¹²⁵ (a normal number, no denormal slow path) rather than 0; for z above about 104,
    /// 2ᵗ underflows and σ is 1. A NaN stays NaN (and is caught as a non-finite gradient).
    #[inline]
    #[target_feature(enable = "avx512f,avx512dq")]
    pub(super) fn sigmoid(z: __m512) -> __m512 {
        let t = _mm512_mul_ps(z, _mm512_set1_ps(-std::f32::consts::LOG2_E));
        // vminps returns its second operand when either is NaN: t second keeps a NaN.
        let t = _mm512_min_ps(_mm512_set1_ps(125.0), t);
        // imm 0x09: keep no fraction bits of the rounded value, round down, no exceptions.
        let f = _mm512_reduce_ps::<0x09>(t);
        let mut q = _mm512_set1_ps(1.877_576_7e-3);
        q = _mm512_fmadd_ps(q, f, _mm512_set1_ps(8.989_341e-3));
        q = _mm512_fmadd_ps(q, f, _mm512_set1_ps(5.582_631_7e-2));
        q = _mm512_fmadd_ps(q, f, _mm512_set1_ps(2.401_536_2e-1));
        q = _mm512_fmadd_ps(q, f, _mm512_set1_ps(6.931_531e-1));
        q = _mm512_fmadd_ps(q, f, _mm512_set1_ps(9.999_999_3e-1));
        let den = _mm512_add_ps(_mm512_set1_ps(1.0), _mm512_scalef_ps(q, t));
        let r = _mm512_rcp14_ps(den);
        _mm512_mul_ps(r, _mm512_fnmadd_ps(den, r, _mm512_set1_ps(2.0)))
    }

    /// Round-to-nearest-even f32 → bf16 of 16 lanes: `vcvtneps2bf16` (every kernel that
    /// uses this module's SIMD paths has AVX-512-BF16). It equals the scalar `f32_to_bf16`
    /// for normal numbers; denormals become zero.
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
    pub(super) fn to_bf16(v: __m512) -> __m256i {
        // SAFETY: __m256bh and __m256i are both 256 bits of plain data.
        unsafe { std::mem::transmute::<__m256bh, __m256i>(_mm512_cvtneps_pbh(v)) }
    }

    /// [`super::silu_forward_stripe`]: 16 lanes at a time, then the last `n % 16` columns
    /// one by one.
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx512f,avx512dq,avx512bw,avx512bf16")]
    pub(super) unsafe fn silu_forward_stripe(
        c: &[f32],
        ldc: usize,
        bias: &[f32],
        d: &mut [f32],
        ldd: usize,
        post: &mut [Bf16],
        ldp: usize,
        col: usize,
    ) {
        let n = bias.len();
        let (cp, bp, dp, pp) = (c.as_ptr(), bias.as_ptr(), d.as_mut_ptr(), post.as_mut_ptr());
        let tail = n - n % 16;
        for r in 0..32 {
            // SAFETY (both loops): row r < 32, columns below n: inside every view (the caller
            // asserted the bounds of the 32-row stripe).
            for j in (0..tail).step_by(16) {
                unsafe {
                    silu_step(
                        cp.add(r * ldc + j),
                        bp.add(j),
                        dp.add(r * ldd + j),
                        pp.add(r * ldp + col + j),
                    )
                };
            }
            for j in tail..n {
                unsafe {
                    let (z, s) = super::silu_parts(*cp.add(r * ldc + j) + *bp.add(j));
                    *dp.add(r * ldd + j) = s * (1.0 + z * (1.0 - s));
                    *pp.add(r * ldp + col + j) = f32_to_bf16(z * s);
                }
            }
        }
    }

    /// 16 lanes of [`super::silu_forward_stripe`].
    #[inline]
    #[target_feature(enable = "avx512f,avx512dq,avx512bw,avx512bf16")]
    unsafe fn silu_step(c: *const f32, b: *const f32, d: *mut f32, p: *mut Bf16) {
        let one = _mm512_set1_ps(1.0);
        // SAFETY: 16 elements at each pointer (the caller's bounds).
        unsafe {
            let z = _mm512_add_ps(_mm512_loadu_ps(c), _mm512_loadu_ps(b));
            let s = sigmoid(z);
            // SiLU(z) = z·s; SiLU'(z) = s·(1 + z·(1 − s)) = s + SiLU(z)·(1 − s).
            let post = _mm512_mul_ps(z, s);
            let ds = _mm512_fmadd_ps(post, _mm512_sub_ps(one, s), s);
            _mm512_storeu_ps(d, ds);
            _mm256_storeu_si256(p.cast(), to_bf16(post));
        }
    }

    /// Transposes the 16 × 16 block `r` (row i in `r[i]`) in registers.
    #[inline]
    #[target_feature(enable = "avx512f")]
    pub(crate) fn transpose16(r: &mut [__m512; 16]) {
        let mut t = [_mm512_setzero_ps(); 16];
        for i in 0..8 {
            t[2 * i] = _mm512_unpacklo_ps(r[2 * i], r[2 * i + 1]);
            t[2 * i + 1] = _mm512_unpackhi_ps(r[2 * i], r[2 * i + 1]);
        }
        // u[4i + j] lane l = column 4l + j of rows 4i..4i+4.
        let mut u = [_mm512_setzero_ps(); 16];
        for i in 0..4 {
            u[4 * i] = _mm512_shuffle_ps::<0x44>(t[4 * i], t[4 * i + 2]);
            u[4 * i + 1] = _mm512_shuffle_ps::<0xEE>(t[4 * i], t[4 * i + 2]);
            u[4 * i + 2] = _mm512_shuffle_ps::<0x44>(t[4 * i + 1], t[4 * i + 3]);
            u[4 * i + 3] = _mm512_shuffle_ps::<0xEE>(t[4 * i + 1], t[4 * i + 3]);
        }
        for j in 0..4 {
            let v = _mm512_shuffle_f32x4::<0x88>(u[j], u[4 + j]);
            let w = _mm512_shuffle_f32x4::<0xDD>(u[j], u[4 + j]);
            let v2 = _mm512_shuffle_f32x4::<0x88>(u[8 + j], u[12 + j]);
            let w2 = _mm512_shuffle_f32x4::<0xDD>(u[8 + j], u[12 + j]);
            r[j] = _mm512_shuffle_f32x4::<0x88>(v, v2);
            r[8 + j] = _mm512_shuffle_f32x4::<0xDD>(v, v2);
            r[4 + j] = _mm512_shuffle_f32x4::<0x88>(w, w2);
            r[12 + j] = _mm512_shuffle_f32x4::<0xDD>(w, w2);
        }
    }

    /// See [`super::dz_stripe`].
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
    pub(super) unsafe fn dz_stripe(
        g: &[f32],
        dsilu: Option<&[f32]>,
        ld: usize,
        n: usize,
        bias_grad: &mut [f32],
        dz: &mut [Bf16],
        dzt: &mut [Bf16],
        (r0, rows): (usize, usize),
    ) {
        let last = 31 * ld + n;
        assert!(g.len() >= last && dz.len() >= last && dsilu.is_none_or(|d| d.len() >= last));
        assert!(r0 + 32 <= rows && dzt.len() >= (n - 1) * rows + r0 + 32);
        for half in [0usize, 16] {
            for c0 in (0..n).step_by(16) {
                let mut blk = [_mm512_setzero_ps(); 16];
                // SAFETY: rows half..half+16 × columns c0..c0+16 lie inside the stripe
                // (asserted above).
                unsafe {
                    let mut acc = _mm512_loadu_ps(bias_grad.as_ptr().add(c0));
                    for (i, v) in blk.iter_mut().enumerate() {
                        let at = (half + i) * ld + c0;
                        let mut x = _mm512_loadu_ps(g.as_ptr().add(at));
                        if let Some(d) = dsilu {
                            x = _mm512_mul_ps(x, _mm512_loadu_ps(d.as_ptr().add(at)));
                        }
                        _mm256_storeu_si256(dz.as_mut_ptr().add(at).cast(), to_bf16(x));
                        acc = _mm512_add_ps(acc, x);
                        *v = x;
                    }
                    _mm512_storeu_ps(bias_grad.as_mut_ptr().add(c0), acc);
                    transpose16(&mut blk);
                    for (j, v) in blk.iter().enumerate() {
                        let at = (c0 + j) * rows + r0 + half;
                        _mm256_storeu_si256(dzt.as_mut_ptr().add(at).cast(), to_bf16(*v));
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Far outside the polynomial's comfort: SiLU saturates to 0 and to z, its derivative to 0
    /// and 1, with nothing non-finite; a NaN pre-activation stays NaN.
    #[test]
    fn simd_silu_saturates_and_keeps_nan() {
        if !Kernel::Avx512Bf16.available() {
            return;
        }
        let zs = [
            -1e30f32,
            -1000.0,
            -104.0,
            -89.0,
            -88.0,
            -20.0,
            -1e-30,
            0.0,
            1e-30,
            20.0,
            88.0,
            89.0,
            104.0,
            1000.0,
            1e30,
            f32::NAN,
        ];
        let n = zs.len();
        let mut c = vec![0.0f32; STRIPE * n];
        c[..n].copy_from_slice(&zs);
        let bias = vec![0.0f32; n];
        let (mut ds, mut post) = (vec![0.0f32; STRIPE * n], vec![0u16; STRIPE * n]);
        silu_forward_stripe(
            Kernel::Avx512Bf16,
            &c,
            n,
            &bias,
            &mut ds,
            n,
            &mut post,
            n,
            0,
        );
        for (j, &z) in zs.iter().enumerate() {
            let (d, p) = (ds[j], crate::bf16_to_f32(post[j]));
            if z.is_nan() {
                assert!(d.is_nan() && p.is_nan(), "NaN in, {d} / {p} out");
                continue;
            }
            let (sd, sp) = {
                let s = sigmoid(z);
                (s * (1.0 + z * (1.0 - s)), z * s)
            };
            assert!(d.is_finite() && p.is_finite(), "z = {z}: {d} / {p}");
            assert!((d - sd).abs() <= 1e-3, "SiLU'({z}) = {d}, want {sd}");
            assert!(
                (p - sp).abs() <= 1e-2 * sp.abs().max(1e-3),
                "SiLU({z}) = {p}, want {sp}"
            );
        }
    }

    #[test]
    fn simd_and_scalar_stripes_agree() {
        if !Kernel::Avx512Bf16.available() {
            return;
        }
        let (ld, n, rows, r0) = (64usize, 48usize, 96usize, 32usize);
        let g0: Vec<f32> = (0..32 * ld)
            .map(|i| ((i * 37 % 101) as f32 - 50.0) * 0.013)
            .collect();
        let d: Vec<f32> = (0..32 * ld)
            .map(|i| ((i * 13 % 29) as f32) * 0.05)
            .collect();
        let run = |k: Kernel, with_d: bool| {
            let g = g0.clone();
            let mut bg = vec![0.25f32; n];
            let mut dz = vec![0u16; 32 * ld];
            let mut dzt = vec![0u16; n * rows];
            dz_stripe(
                k,
                &g,
                with_d.then_some(&d[..]),
                ld,
                n,
                &mut bg,
                &mut dz,
                &mut dzt,
                (r0, rows),
            );
            (g, bg, dz, dzt)
        };
        for with_d in [false, true] {
            let (g1, b1, z1, t1) = run(Kernel::Avx512Bf16, with_d);
            let (g2, b2, z2, t2) = run(Kernel::Portable, with_d);
            assert_eq!(g1, g2, "dz");
            assert_eq!(z1, z2, "dz bf16 rows");
            assert_eq!(t1, t2, "dz bf16 columns (transpose)");
            for (a, b) in b1.iter().zip(&b2) {
                assert!(
                    (a - b).abs() <= 1e-6 * b.abs().max(1.0),
                    "bias grad {a} vs {b}"
                );
            }
            // The transpose is the transpose.
            for r in 0..32 {
                for j in 0..n {
                    assert_eq!(t1[j * rows + r0 + r], z1[r * ld + j]);
                }
            }
        }
        let c: Vec<f32> = (0..32 * ld)
            .map(|i| ((i * 7 % 53) as f32 - 26.0) * 0.3)
            .collect();
        let bias: Vec<f32> = (0..40).map(|i| 0.01 * i as f32).collect();
        let fw = |k: Kernel| {
            let mut ds = vec![0.0f32; 32 * ld];
            let mut post = vec![0u16; 32 * 80];
            silu_forward_stripe(k, &c, ld, &bias, &mut ds, ld, &mut post, 80, 3);
            (ds, post)
        };
        let (d1, p1) = fw(Kernel::Avx512Bf16);
        let (d2, p2) = fw(Kernel::Portable);
        // σ is good to about 2·10⁻⁷ relative in the SIMD path; SiLU' = s·(1 + z·(1 − s))
        // carries that error times 1 + |z| (z up to about 8 here).
        for (i, (a, b)) in d1.iter().zip(&d2).enumerate() {
            let (r, j) = (i / ld, i % ld);
            let z = if j < bias.len() {
                c[r * ld + j] + bias[j]
            } else {
                0.0
            };
            assert!(
                (a - b).abs() <= 1e-6 * (1.0 + z.abs()),
                "dsilu at z = {z}: {a} vs {b}"
            );
        }
        for (a, b) in p1.iter().zip(&p2) {
            assert!(
                (i32::from(*a) - i32::from(*b)).abs() <= 1,
                "post {a} vs {b}"
            );
        }
    }
}
