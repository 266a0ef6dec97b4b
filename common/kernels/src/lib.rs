//! Compute kernels of the policy network's mixed-precision path: bf16 matrix products with f32
//! accumulation and the vectorised activations around them.
//!
//! Three implementations of the same contract, chosen at run time ([`Kernel::detect`]):
//! - [`Kernel::Amx`]: Intel AMX tiles (`tdpbf16ps`), 32 × 32 output blocks in four accumulator
//!   tiles, written with stable `asm!` (Rust's AMX intrinsics are nightly-only). Linux requires
//!   a process to ask for the tile-data state before its first tile instruction
//!   (`arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)`); detection does that.
//! - [`Kernel::Avx512Bf16`]: AVX-512-BF16 `vdpbf16ps`, 4 × 32 register blocks.
//! - [`Kernel::Portable`]: any CPU. Operands are the same bf16 values, widened to f32 and
//!   multiplied by the `gemm` crate; elementwise work is scalar.
//!
//! All three compute the same thing up to the order of f32 accumulation: each product of two
//! bf16 values is exact in f32, so they differ only by rounding of the sums.
//!
//! Layouts (all row-major, element strides in elements):
//! - A: bf16 `[m, k]`, leading dimension `lda`.
//! - B: bf16 in the *pair-interleaved* (VNNI) layout `[k/2][n][2]`: row `p` holds, for each
//!   column `j`, `B[2p][j]` then `B[2p+1][j]`. This is what an AMX B tile and `vdpbf16ps`
//!   read directly; [`pack_pairs`] builds it.
//! - C: f32 `[m, n]`, leading dimension `ldc`.
//!
//! `m`, `n` and `k` must be multiples of [`BLOCK`] (32); callers pad with zeros.

mod aligned;
#[cfg(target_arch = "x86_64")]
mod amx;
#[cfg(target_arch = "x86_64")]
mod avx512;
pub mod bf16;
pub mod vmath;

pub use aligned::{AlignedVec, LINE};
pub use bf16::{bf16_to_f32, f32_to_bf16, pack_pairs, pack_pairs_transposed, Bf16};

use std::sync::OnceLock;

/// The granularity of every matrix dimension the kernels accept.
pub const BLOCK: usize = 32;

/// Rounds `n` up to a multiple of [`BLOCK`].
pub const fn padded(n: usize) -> usize {
    n.div_ceil(BLOCK) * BLOCK
}

/// Which implementation runs the bf16 products and the activations.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Kernel {
    /// AMX tiles for the products, AVX-512 for the elementwise work.
    Amx,
    /// AVX-512-BF16 dot products, AVX-512 for the elementwise work.
    Avx512Bf16,
    /// No SIMD requirement: widened to f32, `gemm` for products, scalar elementwise.
    Portable,
}

/// The environment variable that forces a kernel: `amx`, `avx512bf16` or `portable`.
pub const KERNEL_ENV: &str = "ROVERFLY_BF16_KERNEL";

impl Kernel {
    /// Every kernel, fastest first.
    pub const ALL: [Kernel; 3] = [Kernel::Amx, Kernel::Avx512Bf16, Kernel::Portable];

    /// The name used in logs, configs and [`KERNEL_ENV`].
    pub fn name(self) -> &'static str {
        match self {
            Self::Amx => "amx",
            Self::Avx512Bf16 => "avx512bf16",
            Self::Portable => "portable",
        }
    }

    /// Parses [`Kernel::name`].
    pub fn from_name(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.name() == s)
    }

    /// Whether this CPU (and, for AMX, the operating system) can run the kernel. The first
    /// AMX query asks Linux for the tile-data permission.
    pub fn available(self) -> bool {
        match self {
            Self::Amx => amx_ready(),
            Self::Avx512Bf16 => avx512_bf16_ready(),
            Self::Portable => true,
        }
    }

    /// The fastest available kernel, or the one [`KERNEL_ENV`] names. A forced kernel the CPU
    /// cannot run, or an unknown name, is an error naming it.
    pub fn detect() -> Result<Kernel, String> {
        match std::env::var(KERNEL_ENV) {
            Ok(name) if !name.is_empty() => {
                let k = Kernel::from_name(&name).ok_or_else(|| {
                    format!("{KERNEL_ENV}={name:?}: expected amx, avx512bf16 or portable")
                })?;
                if k.available() {
                    Ok(k)
                } else {
                    Err(format!(
                        "{KERNEL_ENV}={name}: this CPU cannot run that kernel"
                    ))
                }
            }
            _ => Ok(Self::best()),
        }
    }

    /// The fastest kernel this CPU runs.
    pub fn best() -> Kernel {
        Self::ALL
            .into_iter()
            .find(|k| k.available())
            .unwrap_or(Kernel::Portable)
    }

    /// Whether the elementwise work may use AVX-512.
    pub fn simd(self) -> bool {
        !matches!(self, Self::Portable)
    }
}

#[cfg(target_arch = "x86_64")]
fn avx512_bf16_ready() -> bool {
    std::is_x86_feature_detected!("avx512f")
        && std::is_x86_feature_detected!("avx512dq")
        && std::is_x86_feature_detected!("avx512bw")
        && std::is_x86_feature_detected!("avx512bf16")
}

#[cfg(not(target_arch = "x86_64"))]
fn avx512_bf16_ready() -> bool {
    false
}

#[cfg(target_arch = "x86_64")]
fn amx_ready() -> bool {
    static READY: OnceLock<bool> = OnceLock::new();
    *READY.get_or_init(|| avx512_bf16_ready() && amx::cpu_has_amx() && amx::request_permission())
}

#[cfg(not(target_arch = "x86_64"))]
fn amx_ready() -> bool {
    let _ = OnceLock::<bool>::new;
    false
}

/// `C = A·B` (or `C += A·B` with `accumulate`), bf16 operands, f32 accumulation.
///
/// After each 32-row stripe of C is complete, `stripe(row0, rows)` is called with the stripe's
/// rows so the caller can finish them while they are in cache (bias, activation, conversion).
///
/// # Panics
/// If a dimension is not a multiple of [`BLOCK`] or a view runs past its slice (a bug in the
/// caller), or if `kernel` is not available on this CPU.
#[allow(clippy::too_many_arguments)]
pub fn gemm_bf16(
    kernel: Kernel,
    (m, n, k): (usize, usize, usize),
    a: &[Bf16],
    lda: usize,
    b: &[Bf16],
    c: &mut [f32],
    ldc: usize,
    accumulate: bool,
    stripe: &mut dyn FnMut(&mut [f32], usize),
) {
    assert!(
        m.is_multiple_of(BLOCK) && n.is_multiple_of(BLOCK) && k.is_multiple_of(BLOCK),
        "gemm_bf16: {m}×{n}×{k} is not a multiple of {BLOCK}"
    );
    if m == 0 || n == 0 {
        return;
    }
    assert!(
        lda >= k && ldc >= n,
        "gemm_bf16: leading dimension too small"
    );
    assert!((m - 1) * lda + k <= a.len(), "gemm_bf16: A out of bounds");
    assert!(k * n <= b.len(), "gemm_bf16: B out of bounds");
    assert!((m - 1) * ldc + n <= c.len(), "gemm_bf16: C out of bounds");
    assert!(
        kernel.available(),
        "gemm_bf16: kernel {} unavailable",
        kernel.name()
    );
    match kernel {
        // SAFETY: availability checked above; every view is in bounds (checked above) and
        // the kernels address only inside them.
        #[cfg(target_arch = "x86_64")]
        Kernel::Amx => unsafe { amx::gemm(m, n, k, a, lda, b, c, ldc, accumulate, stripe) },
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx512Bf16 => unsafe {
            avx512::gemm(m, n, k, a, lda, b, c, ldc, accumulate, stripe)
        },
        // Off x86-64 only the portable kernel is ever available (checked above).
        _ => portable_gemm(m, n, k, a, lda, b, c, ldc, accumulate, stripe),
    }
}

#[allow(clippy::too_many_arguments)]
fn portable_gemm(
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
    // B back to plain [k, n] f32; A row stripes widened on the way.
    let mut bf = vec![0.0f32; k * n];
    for p in 0..k / 2 {
        for j in 0..n {
            bf[2 * p * n + j] = bf16_to_f32(b[(p * n + j) * 2]);
            bf[(2 * p + 1) * n + j] = bf16_to_f32(b[(p * n + j) * 2 + 1]);
        }
    }
    let mut af = vec![0.0f32; BLOCK * k];
    for r0 in (0..m).step_by(BLOCK) {
        for r in 0..BLOCK {
            let src = &a[(r0 + r) * lda..(r0 + r) * lda + k];
            for (d, &s) in af[r * k..(r + 1) * k].iter_mut().zip(src) {
                *d = bf16_to_f32(s);
            }
        }
        let cs = &mut c[r0 * ldc..];
        // SAFETY: A is BLOCK×k (lda k), B k×n (ldb n), C BLOCK×n (ldc) inside `cs` (bounds
        // checked by the caller); the buffers do not alias.
        unsafe {
            gemm::gemm(
                BLOCK,
                n,
                k,
                cs.as_mut_ptr(),
                1,
                ldc as isize,
                accumulate,
                af.as_ptr(),
                1,
                k as isize,
                bf.as_ptr(),
                1,
                n as isize,
                1.0,
                1.0,
                false,
                false,
                false,
                gemm::Parallelism::None,
            );
        }
        let end = ((BLOCK - 1) * ldc + n).min(cs.len());
        stripe(&mut cs[..end], r0);
    }
}
