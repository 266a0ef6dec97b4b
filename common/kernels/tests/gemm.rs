//! Every kernel against an f64 product of the same bf16 operands, and the packings against
//! their definitions.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use roverfly_kernels::bf16::{convert_rows, interleave_rows};
use roverfly_kernels::{
    bf16_to_f32, f32_to_bf16, gemm_bf16, pack_pairs, pack_pairs_transposed, Kernel,
};

fn random(n: usize, rng: &mut ChaCha8Rng) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect()
}

/// A `[m,k]`, B `[k,n]` f32; returns (the kernel's C, the f64 reference of the rounded operands).
fn run(
    kernel: Kernel,
    m: usize,
    n: usize,
    k: usize,
    accumulate: bool,
    seed: u64,
) -> (Vec<f32>, Vec<f64>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let a = random(m * k, &mut rng);
    let b = random(k * n, &mut rng);
    let c0 = random(m * n, &mut rng);
    let lda = k + 32; // a leading dimension past the row
    let mut ab = vec![0u16; m * lda];
    convert_rows(&a, k, (m, k), &mut ab, lda, 0);
    let bp = pack_pairs(&b, n, (k, n), (k, n));
    let mut c = if accumulate {
        c0.clone()
    } else {
        vec![f32::NAN; m * n]
    };
    let mut stripes = Vec::new();
    gemm_bf16(
        kernel,
        (m, n, k),
        &ab,
        lda,
        &bp,
        &mut c,
        n,
        accumulate,
        &mut |s, r0| {
            stripes.push((r0, s.len()));
        },
    );
    assert_eq!(stripes.len(), m / 32, "one stripe callback per 32 rows");
    for (i, (r0, len)) in stripes.iter().enumerate() {
        assert_eq!(*r0, 32 * i);
        assert_eq!(*len, 31 * n + n);
    }
    let mut want = vec![0.0f64; m * n];
    for i in 0..m {
        for j in 0..n {
            let mut s = if accumulate {
                f64::from(c0[i * n + j])
            } else {
                0.0
            };
            for p in 0..k {
                s += f64::from(bf16_to_f32(f32_to_bf16(a[i * k + p])))
                    * f64::from(bf16_to_f32(f32_to_bf16(b[p * n + j])));
            }
            want[i * n + j] = s;
        }
    }
    (c, want)
}

#[test]
fn every_available_kernel_matches_the_f64_product_of_its_bf16_operands() {
    let mut ran = Vec::new();
    for kernel in Kernel::ALL {
        if !kernel.available() {
            continue;
        }
        ran.push(kernel.name());
        for (m, n, k) in [(32, 32, 32), (64, 96, 224), (96, 32, 512), (32, 256, 160)] {
            for accumulate in [false, true] {
                let (c, want) = run(kernel, m, n, k, accumulate, (m * n + k) as u64);
                for (i, (&got, &w)) in c.iter().zip(&want).enumerate() {
                    // Exact products, f32 sums of k terms of magnitude ≤ 1.
                    let tol = 1e-6 * (k as f64).sqrt() * 4.0 + 1e-6 * w.abs();
                    assert!(
                        (f64::from(got) - w).abs() <= tol,
                        "{}: {m}x{n}x{k} acc={accumulate}: C[{i}] = {got}, want {w}",
                        kernel.name()
                    );
                }
            }
        }
    }
    assert!(ran.contains(&"portable"), "the portable kernel always runs");
    eprintln!("kernels tested: {ran:?}");
}

#[test]
fn the_fast_kernels_agree_with_the_portable_one_to_rounding() {
    let (m, n, k) = (64, 64, 256);
    let (p, _) = run(Kernel::Portable, m, n, k, false, 7);
    for kernel in [Kernel::Amx, Kernel::Avx512Bf16] {
        if !kernel.available() {
            continue;
        }
        let (c, _) = run(kernel, m, n, k, false, 7);
        let worst = c
            .iter()
            .zip(&p)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(
            worst < 1e-4,
            "{}: max |Δ| {worst} against portable",
            kernel.name()
        );
    }
}

#[test]
fn packings_follow_their_definitions() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    // Small, odd and wide shapes: the vector paths run 16 columns at a time with a scalar tail
    // and pad an odd last row pair.
    for (k, n) in [(6usize, 5usize), (37, 70), (64, 48), (1, 16)] {
        let (kp, np) = (k.next_multiple_of(32), n.next_multiple_of(32));
        let w = random(k * n, &mut rng);
        let p = pack_pairs(&w, n, (k, n), (kp, np));
        for r in 0..kp {
            for j in 0..np {
                let got = p[((r / 2) * np + j) * 2 + r % 2];
                let want = if r < k && j < n {
                    f32_to_bf16(w[r * n + j])
                } else {
                    0
                };
                assert_eq!(got, want, "pack_pairs {k}×{n} at ({r},{j})");
            }
        }
        // Transposed: B = srcᵀ with src [n, k] read from the same buffer: B[r][j] = src[j][r].
        let (tk, tn) = (n, k);
        let (tkp, tnp) = (tk.next_multiple_of(32), tn.next_multiple_of(32));
        let t = pack_pairs_transposed(&w, n, (tn, tk), (tkp, tnp));
        for r in 0..tkp {
            for j in 0..tnp {
                let want = if r < tk && j < tn {
                    f32_to_bf16(w[j * n + r])
                } else {
                    0
                };
                assert_eq!(
                    t[((r / 2) * tnp + j) * 2 + r % 2],
                    want,
                    "pack_pairs_transposed {tn}×{tk} at ({r},{j})"
                );
            }
        }
    }
    // Interleaving bf16 rows (scalar and AVX-512 paths: n = 64 takes the vector path).
    for n in [5usize, 64] {
        let rows = 4;
        let src: Vec<u16> = (0..rows * (n + 3)).map(|i| i as u16).collect();
        let mut dst = vec![0u16; rows * n];
        interleave_rows(&src, n + 3, 2, (rows, n), &mut dst);
        for r in 0..rows {
            for j in 0..n {
                assert_eq!(
                    dst[((r / 2) * n + j) * 2 + r % 2],
                    src[r * (n + 3) + 2 + j],
                    "interleave n={n} ({r},{j})"
                );
            }
        }
    }
}

#[test]
fn conversion_rounds_to_nearest_even_in_both_paths() {
    let xs: Vec<f32> = vec![
        1.0,
        f32::from_bits(0x3f80_8000), // a tie: rounds to even (down)
        f32::from_bits(0x3f81_8000), // a tie: rounds to even (up)
        f32::from_bits(0x3f80_8001),
        -2.5e-3,
        f32::INFINITY,
        f32::NAN,
        65504.0,
        1e-40,
        0.0,
        -0.0,
        3.0e38,
        7.0,
        -7.0,
        0.1,
        0.2,
        0.3,
    ];
    let want: Vec<u16> = vec![
        0x3f80, 0x3f80, 0x3f82, 0x3f81, 0, 0x7f80, 0, 0, 0, 0, 0x8000, 0, 0x40e0, 0xc0e0, 0x3dcd,
        0x3e4d, 0x3e9a,
    ];
    let mut out = vec![0u16; xs.len()];
    roverfly_kernels::bf16::convert_slice(&xs, &mut out);
    for (i, (&x, &o)) in xs.iter().zip(&out).enumerate() {
        assert_eq!(o, f32_to_bf16(x), "vector and scalar differ at {x}");
        if x.is_nan() {
            assert!(bf16_to_f32(o).is_nan());
        } else if want[i] != 0 || x == 0.0 && x.is_sign_positive() {
            assert_eq!(o, want[i], "bf16({x})");
        }
    }
}
