//! Peak probes (register-resident, no memory traffic) and the bf16 products at the learner's
//! shapes. Prints GFLOP/s per core; run with `cargo bench -p roverfly-kernels --bench kernels`.

use std::time::Instant;

use roverfly_kernels::vmath::{dz_stripe, silu_forward_stripe, STRIPE};
use roverfly_kernels::{gemm_bf16, padded, Kernel};

fn best_of<F: FnMut() -> f64>(runs: usize, mut f: F) -> f64 {
    (0..runs).map(|_| f()).fold(0.0, f64::max)
}

#[cfg(target_arch = "x86_64")]
mod peak {
    use std::arch::asm;
    use std::arch::x86_64::*;
    use std::time::Instant;

    /// tdpbf16ps into 4 accumulators from 2 A and 2 B tiles: 16·16·32·2 FLOP each.
    pub(super) fn amx(iters: usize) -> f64 {
        let mut cfg = [0u8; 64];
        cfg[0] = 1;
        for t in 0..8 {
            cfg[16 + 2 * t] = 64;
            cfg[48 + t] = 16;
        }
        let zeros = vec![0u16; 16 * 32];
        let t0 = Instant::now();
        // SAFETY: AMX available (checked by the caller); tiles loaded from a 1 KiB buffer.
        unsafe {
            asm!("ldtilecfg [{}]", in(reg) cfg.as_ptr(), options(nostack, readonly));
            asm!("tilezero tmm0", "tilezero tmm1", "tilezero tmm2", "tilezero tmm3",
                 "tileloadd tmm4, [{p} + {s}*1]", "tileloadd tmm5, [{p} + {s}*1]",
                 "tileloadd tmm6, [{p} + {s}*1]", "tileloadd tmm7, [{p} + {s}*1]",
                 p = in(reg) zeros.as_ptr(), s = in(reg) 64usize, options(nostack, readonly));
            for _ in 0..iters {
                asm!(
                    "tdpbf16ps tmm0, tmm4, tmm6",
                    "tdpbf16ps tmm1, tmm4, tmm7",
                    "tdpbf16ps tmm2, tmm5, tmm6",
                    "tdpbf16ps tmm3, tmm5, tmm7",
                    options(nostack, nomem)
                );
            }
            asm!("tilerelease", options(nostack, nomem));
        }
        let s = t0.elapsed().as_secs_f64();
        (iters * 4 * 16 * 16 * 32 * 2) as f64 / s / 1e9
    }

    /// 16 independent vdpbf16ps chains: 16 lanes · 2 products · 2 FLOP each.
    #[target_feature(enable = "avx512f,avx512bf16")]
    pub(super) fn avx512_bf16(iters: usize) -> f64 {
        let a: __m512bh = unsafe { std::mem::transmute(_mm512_set1_epi32(0x3f80_3f80)) };
        let mut acc = [_mm512_setzero_ps(); 16];
        let t0 = Instant::now();
        for _ in 0..iters {
            for v in acc.iter_mut() {
                *v = _mm512_dpbf16_ps(*v, a, a);
            }
        }
        let s = t0.elapsed().as_secs_f64();
        std::hint::black_box(acc);
        (iters * 16 * 16 * 4) as f64 / s / 1e9
    }

    /// 16 independent f32 FMA chains: 16 lanes · 2 FLOP each.
    #[target_feature(enable = "avx512f")]
    pub(super) fn avx512_f32(iters: usize) -> f64 {
        let a = _mm512_set1_ps(1.0);
        let mut acc = [_mm512_setzero_ps(); 16];
        let t0 = Instant::now();
        for _ in 0..iters {
            for v in acc.iter_mut() {
                *v = _mm512_fmadd_ps(*v, a, a);
            }
        }
        let s = t0.elapsed().as_secs_f64();
        std::hint::black_box(acc);
        (iters * 16 * 16 * 2) as f64 / s / 1e9
    }
}

fn main() {
    let filter: Option<String> = std::env::args().skip(1).find(|a| !a.starts_with('-'));
    let want = |name: &str| filter.as_deref().is_none_or(|f| name.contains(f));
    println!(
        "kernels on this CPU: {:?}",
        Kernel::ALL
            .iter()
            .filter(|k| k.available())
            .map(|k| k.name())
            .collect::<Vec<_>>()
    );
    #[cfg(target_arch = "x86_64")]
    if want("peak") {
        if Kernel::Amx.available() {
            println!(
                "peak/amx_bf16        {:8.0} GFLOP/s",
                best_of(5, || peak::amx(2_000_000))
            );
        }
        if Kernel::Avx512Bf16.available() {
            // SAFETY: AVX-512-BF16 available (checked).
            println!(
                "peak/avx512_bf16     {:8.0} GFLOP/s",
                best_of(5, || unsafe { peak::avx512_bf16(2_000_000) })
            );
        }
        if std::is_x86_feature_detected!("avx512f") {
            // SAFETY: AVX-512F available (checked).
            println!(
                "peak/avx512_f32_fma  {:8.0} GFLOP/s",
                best_of(5, || unsafe { peak::avx512_f32(2_000_000) })
            );
        }
    }
    // The learner's products at 512 rows per thread: forward, dX and dW of the paper
    // network's widest layers.
    let shapes = [
        ("fwd 512x256x160 (trunk.0)", 512, 256, 160),
        ("fwd 512x256x256 (trunk.1)", 512, 256, 256),
        ("fwd 512x128x224 (history.0)", 512, 128, 224),
        ("dW 256x256x512", 256, 256, 512),
        ("dX 512x160x256", 512, 160, 256),
        ("act 32x256x256", 32, 256, 256),
    ];
    // The products' epilogues on one 32-row stripe of a 256-wide layer (hot in cache):
    // bias + SiLU + its derivative + bf16 (forward), and dz = g ⊙ SiLU' + bias gradient +
    // bf16 rows and columns (backward). Elements per second.
    for kernel in Kernel::ALL.into_iter().filter(|k| k.available()) {
        let tag = format!("epilogue/{}", kernel.name());
        if !want(&tag) {
            continue;
        }
        let n = 256;
        let c: Vec<f32> = (0..STRIPE * n)
            .map(|i| ((i * 37 % 101) as f32 - 50.0) * 0.05)
            .collect();
        let bias = vec![0.01f32; n];
        let mut dsilu = vec![0.0f32; STRIPE * n];
        let mut post = vec![0u16; STRIPE * n];
        let reps = 20_000;
        let fwd = best_of(5, || {
            let t0 = Instant::now();
            for _ in 0..reps {
                silu_forward_stripe(kernel, &c, n, &bias, &mut dsilu, n, &mut post, n, 0);
            }
            (STRIPE * n * reps) as f64 / t0.elapsed().as_secs_f64() / 1e9
        });
        let (rows, mut bg) = (512, vec![0.0f32; n]);
        let mut dz = vec![0u16; STRIPE * n];
        let mut dzt = vec![0u16; n * (rows + 32)];
        let bwd = best_of(5, || {
            let t0 = Instant::now();
            for k in 0..reps {
                let r0 = (k % (rows / STRIPE)) * STRIPE;
                dz_stripe(
                    kernel,
                    &c,
                    Some(&dsilu),
                    n,
                    n,
                    &mut bg,
                    &mut dz,
                    &mut dzt,
                    (r0, rows + 32),
                );
            }
            (STRIPE * n * reps) as f64 / t0.elapsed().as_secs_f64() / 1e9
        });
        println!("{tag:50} silu forward {fwd:6.2} G elements/s, dz {bwd:6.2} G elements/s");
    }
    // One call per 32-row stripe (how the forward pass feeds its epilogue) against one call
    // for 256 rows, per layer shape of the paper network (m, n, k).
    for kernel in Kernel::ALL.into_iter().filter(|k| k.available()) {
        let tag = format!("stripes/{}", kernel.name());
        if !want(&tag) {
            continue;
        }
        for (m, n, k) in [
            (256, 256, 256),
            (256, 256, 160),
            (256, 128, 224),
            (256, 64, 128),
            (256, 32, 64),
            (256, 32, 256),
        ] {
            let a = roverfly_kernels::AlignedVec::from_elem(0x3f80u16, m * k);
            let b = roverfly_kernels::AlignedVec::from_elem(0x3c00u16, k * n);
            let mut c = roverfly_kernels::AlignedVec::from_elem(0.0f32, m * n);
            let reps = 400;
            let mut run = |split: bool| {
                best_of(5, || {
                    let t0 = Instant::now();
                    for _ in 0..reps {
                        if split {
                            for r0 in (0..m).step_by(32) {
                                gemm_bf16(
                                    kernel,
                                    (32, n, k),
                                    &a[r0 * k..],
                                    k,
                                    &b,
                                    &mut c[..32 * n],
                                    n,
                                    false,
                                    &mut |_, _| {},
                                );
                            }
                        } else {
                            gemm_bf16(
                                kernel,
                                (m, n, k),
                                &a,
                                k,
                                &b,
                                &mut c,
                                n,
                                false,
                                &mut |_, _| {},
                            );
                        }
                    }
                    (2 * m * n * k * reps) as f64 / t0.elapsed().as_secs_f64() / 1e9
                })
            };
            let (one, split) = (run(false), run(true));
            println!("{tag}/{m}x{n}x{k}: one call {one:6.0} GFLOP/s, 32-row calls {split:6.0}");
        }
    }
    for kernel in Kernel::ALL.into_iter().filter(|k| k.available()) {
        for &(name, m, n, k) in &shapes {
            let tag = format!("gemm/{}/{name}", kernel.name());
            if !want(&tag) {
                continue;
            }
            let (m, n, k) = (padded(m), padded(n), padded(k));
            // Operands starting on a 64-byte line and 16 bytes past one.
            let line = |skew: usize| {
                let a0 = vec![0x3f80u16; m * k + 64];
                let b0 = vec![0x3c00u16; k * n + 64];
                let mut c0 = vec![0.0f32; m * n + 32];
                let oa = (64 - (a0.as_ptr() as usize) % 64) % 64 / 2 + skew / 2;
                let ob = (64 - (b0.as_ptr() as usize) % 64) % 64 / 2 + skew / 2;
                let oc = (64 - (c0.as_ptr() as usize) % 64) % 64 / 4 + skew / 4;
                let (a, b) = (&a0[oa..oa + m * k], &b0[ob..ob + k * n]);
                let c = &mut c0[oc..oc + m * n];
                let reps = 200;
                best_of(5, || {
                    let t0 = Instant::now();
                    for _ in 0..reps {
                        gemm_bf16(kernel, (m, n, k), a, k, b, c, n, false, &mut |_, _| {});
                    }
                    (2 * m * n * k * reps) as f64 / t0.elapsed().as_secs_f64() / 1e9
                })
            };
            let (aligned, skewed) = (line(0), line(16));
            println!(
                "{tag:50} {aligned:8.0} GFLOP/s (64-byte aligned), {skewed:8.0} (16 bytes off)"
            );
        }
    }
}
