//! The AMX kernel: `tdpbf16ps` on 32 × 32 blocks of C held in four accumulator tiles.
//!
//! Tile use: tmm0–3 accumulate C (rows 0–15 / 16–31 × columns 0–15 / 16–31 of the block),
//! tmm4–5 hold two 16 × 32 A tiles, tmm6–7 two 16-pair × 16-column B tiles. Every tile is
//! configured as 16 rows of 64 bytes. No compiler-generated code uses tile registers (Rust
//! has no stable AMX intrinsics), so state carried between the `asm!` blocks below is safe.

#[cfg(target_arch = "x86_64")]
use std::arch::asm;

use crate::Bf16;

/// CPUID says AMX-TILE and AMX-BF16, and the OS enabled the tile state in XCR0.
#[cfg(target_arch = "x86_64")]
pub(crate) fn cpu_has_amx() -> bool {
    use std::arch::x86_64::{__cpuid, __cpuid_count};
    // Leaf 7 only where the maximum leaf reaches it.
    if __cpuid(0).eax < 7 {
        return false;
    }
    let (edx7, ecx1) = (__cpuid_count(7, 0).edx, __cpuid(1).ecx);
    let amx_bf16 = edx7 & (1 << 22) != 0;
    let amx_tile = edx7 & (1 << 24) != 0;
    let osxsave = ecx1 & (1 << 27) != 0;
    if !(amx_bf16 && amx_tile && osxsave) {
        return false;
    }
    // XCR0 bits 17 (XTILECFG) and 18 (XTILEDATA).
    let xcr0: u64 = {
        let (lo, hi): (u32, u32);
        // SAFETY: XGETBV is available when OSXSAVE is set (checked above).
        unsafe {
            asm!("xgetbv", in("ecx") 0u32, out("eax") lo, out("edx") hi, options(nomem, nostack, preserves_flags));
        }
        (u64::from(hi) << 32) | u64::from(lo)
    };
    xcr0 & (0b11 << 17) == 0b11 << 17
}

/// Asks Linux for permission to use the AMX tile-data state (required once per process
/// before the first tile instruction, kernel 5.16+).
#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
pub(crate) fn request_permission() -> bool {
    const SYS_ARCH_PRCTL: i64 = 158;
    const ARCH_REQ_XCOMP_PERM: i64 = 0x1023;
    const XFEATURE_XTILEDATA: i64 = 18;
    let ret: i64;
    // SAFETY: arch_prctl(ARCH_REQ_XCOMP_PERM) only changes this process's permitted XSAVE
    // features; the syscall clobbers rcx and r11.
    unsafe {
        asm!(
            "syscall",
            inlateout("rax") SYS_ARCH_PRCTL => ret,
            in("rdi") ARCH_REQ_XCOMP_PERM,
            in("rsi") XFEATURE_XTILEDATA,
            lateout("rcx") _,
            lateout("r11") _,
            options(nostack)
        );
    }
    ret == 0
}

#[cfg(all(target_arch = "x86_64", not(target_os = "linux")))]
pub(crate) fn request_permission() -> bool {
    false
}

/// The 64-byte tile configuration: palette 1, every tile 16 rows × 64 bytes.
#[repr(C, align(64))]
struct TileConfig([u8; 64]);

impl TileConfig {
    fn uniform() -> Self {
        let mut c = [0u8; 64];
        c[0] = 1;
        for t in 0..8 {
            c[16 + 2 * t] = 64;
            c[48 + t] = 16;
        }
        Self(c)
    }
}

/// See [`crate::gemm_bf16`]; dimensions multiples of 32, bounds checked by the caller.
///
/// # Safety
/// The CPU has AMX-BF16 and the process has the tile permission; the views are in bounds.
#[cfg(target_arch = "x86_64")]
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
    let cfg = TileConfig::uniform();
    let a_stride = lda * 2;
    let b_stride = n * 4;
    let c_stride = ldc * 4;
    // SAFETY (every block below): the caller checked that A rows i0..i0+32 × columns
    // kk..kk+32, B pair rows kk/2..kk/2+16 × columns j0..j0+32 and C rows i0..i0+32 ×
    // columns j0..j0+32 lie inside their slices; each tile row reads or writes 64 bytes.
    unsafe {
        asm!("ldtilecfg [{}]", in(reg) cfg.0.as_ptr(), options(nostack, readonly));
        for i0 in (0..m).step_by(32) {
            for j0 in (0..n).step_by(32) {
                let c00 = c.as_mut_ptr().add(i0 * ldc + j0);
                let c10 = c00.add(16 * ldc);
                if accumulate {
                    asm!(
                        "tileloadd tmm0, [{c00} + {cs}*1]",
                        "tileloadd tmm1, [{c01} + {cs}*1]",
                        "tileloadd tmm2, [{c10} + {cs}*1]",
                        "tileloadd tmm3, [{c11} + {cs}*1]",
                        c00 = in(reg) c00, c01 = in(reg) c00.add(16),
                        c10 = in(reg) c10, c11 = in(reg) c10.add(16),
                        cs = in(reg) c_stride, options(nostack, readonly)
                    );
                } else {
                    asm!(
                        "tilezero tmm0",
                        "tilezero tmm1",
                        "tilezero tmm2",
                        "tilezero tmm3",
                        options(nostack, nomem)
                    );
                }
                let a0 = a.as_ptr().add(i0 * lda);
                let a1 = a0.add(16 * lda);
                for kk in (0..k).step_by(32) {
                    let b0 = b.as_ptr().add((kk / 2 * n + j0) * 2);
                    asm!(
                        "tileloadd tmm4, [{a0} + {as_}*1]",
                        "tileloadd tmm6, [{b0} + {bs}*1]",
                        "tileloadd tmm5, [{a1} + {as_}*1]",
                        "tdpbf16ps tmm0, tmm4, tmm6",
                        "tileloadd tmm7, [{b1} + {bs}*1]",
                        "tdpbf16ps tmm2, tmm5, tmm6",
                        "tdpbf16ps tmm1, tmm4, tmm7",
                        "tdpbf16ps tmm3, tmm5, tmm7",
                        a0 = in(reg) a0.add(kk), a1 = in(reg) a1.add(kk),
                        b0 = in(reg) b0, b1 = in(reg) b0.add(32),
                        as_ = in(reg) a_stride, bs = in(reg) b_stride,
                        options(nostack, readonly)
                    );
                }
                asm!(
                    "tilestored [{c00} + {cs}*1], tmm0",
                    "tilestored [{c01} + {cs}*1], tmm1",
                    "tilestored [{c10} + {cs}*1], tmm2",
                    "tilestored [{c11} + {cs}*1], tmm3",
                    c00 = in(reg) c00, c01 = in(reg) c00.add(16),
                    c10 = in(reg) c10, c11 = in(reg) c10.add(16),
                    cs = in(reg) c_stride, options(nostack)
                );
            }
            let start = i0 * ldc;
            let end = (start + 31 * ldc + n).min(c.len());
            stripe(&mut c[start..end], i0);
        }
        asm!("tilerelease", options(nostack, nomem));
    }
}
