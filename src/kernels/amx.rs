//! AMX tile kernels (Sapphire Rapids and later): the bf16 block GEMM on `tdpbf16ps`.
//!
//! Safety argument, in one place:
//! * The tile instructions are executed only when `super::caps().amx_bf16` is true: CPUID
//!   reports AMX-TILE and AMX-BF16 and Linux granted this process the tile data state
//!   (`arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)` returned 0). Without that grant
//!   the first tile load would fault.
//! * Tile state is per thread: each thread loads the tile configuration (8 tiles of 16 rows ×
//!   64 bytes) before its first block, remembered in a thread-local flag. Nothing else in the
//!   process uses AMX, so the configuration stays in place (Linux preserves it across context
//!   switches and signals).
//! * Memory: `BlockA::check` (in the caller) proved that each of the 16 rows × 64 bytes that a
//!   tile load reads lies inside the input slice, and the caller checked that the panel holds
//!   `taps·k·32` values. The tile store writes 4 tiles of 16 rows × 64 bytes into `acc`, which
//!   is exactly 32 × 32 f32. The tile registers are not known to the compiler, which never uses
//!   them, so the `asm!` blocks need not declare them.

use std::arch::asm;
use std::cell::Cell;

use super::{Bf16, BlockA, K_ALIGN, MB, NB};

/// CPUID leaf 7 EDX bits: AMX-BF16 (22) and AMX-TILE (24).
const CPUID7_EDX_AMX_BF16: u32 = 1 << 22;
const CPUID7_EDX_AMX_TILE: u32 = 1 << 24;
/// Linux `arch_prctl` codes (arch/x86/include/uapi/asm/prctl.h) and the tile data feature.
const ARCH_REQ_XCOMP_PERM: libc::c_long = 0x1023;
const XFEATURE_XTILEDATA: libc::c_long = 18;

/// Checks CPUID and asks Linux for the tile data permission; true when AMX bf16 may be used.
pub(super) fn request_permission() -> bool {
    // SAFETY: CPUID leaf 7 exists on every x86-64 CPU that has AVX-512 (checked by the caller).
    #[allow(unused_unsafe)]
    let leaf7 = unsafe { std::arch::x86_64::__cpuid_count(7, 0) };
    let want = CPUID7_EDX_AMX_BF16 | CPUID7_EDX_AMX_TILE;
    if leaf7.edx & want != want {
        return false;
    }
    #[cfg(target_os = "linux")]
    {
        // SAFETY: a plain system call with integer arguments; it changes only this process's
        // permitted XSAVE features.
        let r = unsafe { libc::syscall(libc::SYS_arch_prctl, ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA) };
        r == 0
    }
    #[cfg(not(target_os = "linux"))]
    {
        let _ = (ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA);
        false
    }
}

/// The 64-byte tile configuration: palette 1, tiles 0-7 all 16 rows × 64 bytes.
#[repr(C, align(64))]
struct TileConfig([u8; 64]);

impl TileConfig {
    fn all_full() -> Self {
        let mut c = [0u8; 64];
        c[0] = 1; // palette
        for t in 0..8 {
            c[16 + 2 * t] = 64; // bytes per row (u16, little endian)
            c[48 + t] = 16; // rows
        }
        TileConfig(c)
    }
}

thread_local! {
    static CONFIGURED: Cell<bool> = const { Cell::new(false) };
}

fn ensure_configured() {
    CONFIGURED.with(|done| {
        if !done.get() {
            let cfg = TileConfig::all_full();
            // SAFETY: AMX is usable (module comment); `ldtilecfg` reads the 64 bytes of `cfg`.
            unsafe { asm!("ldtilecfg [{}]", in(reg) cfg.0.as_ptr(), options(nostack, readonly)) };
            done.set(true);
        }
    });
}

/// One block: tiles 0-3 hold the 2 × 2 grid of 16 × 16 f32 accumulators, 4-5 the two
/// 16-row halves of A (32 bf16 of K per row), 6-7 the two 16-column halves of the panel.
pub(super) fn bf16_block(a: &BlockA<'_, Bf16>, panel: &[Bf16], acc: &mut [f32; MB * NB]) {
    ensure_configured();
    let lda_bytes = a.lda * 2;
    let kc_n = a.k / K_ALIGN;
    let ap = a.a.as_ptr();
    let bp = panel.as_ptr();
    // SAFETY: see the module comment: feature and permission checked, tile configuration
    // loaded on this thread, every address below bounds-checked by the caller.
    unsafe {
        asm!("tilezero tmm0", "tilezero tmm1", "tilezero tmm2", "tilezero tmm3", options(nostack, nomem));
        for (t, &off) in a.taps.iter().enumerate() {
            let a0 = ap.add(a.base[0] + off);
            let a1 = ap.add(a.base[1] + off);
            for kc in 0..kc_n {
                let b = bp.add((t * kc_n + kc) * 2 * 512);
                asm!(
                    "tileloadd tmm4, [{a0} + {lda}*1]",
                    "tileloadd tmm5, [{a1} + {lda}*1]",
                    "tileloadd tmm6, [{b0} + {s64}*1]",
                    "tileloadd tmm7, [{b1} + {s64}*1]",
                    "tdpbf16ps tmm0, tmm4, tmm6",
                    "tdpbf16ps tmm1, tmm4, tmm7",
                    "tdpbf16ps tmm2, tmm5, tmm6",
                    "tdpbf16ps tmm3, tmm5, tmm7",
                    a0 = in(reg) a0.add(kc * K_ALIGN),
                    a1 = in(reg) a1.add(kc * K_ALIGN),
                    lda = in(reg) lda_bytes,
                    b0 = in(reg) b,
                    b1 = in(reg) b.add(512),
                    s64 = in(reg) 64usize,
                    options(nostack, readonly),
                );
            }
        }
        let c = acc.as_mut_ptr();
        asm!(
            "tilestored [{c0} + {s}*1], tmm0",
            "tilestored [{c1} + {s}*1], tmm1",
            "tilestored [{c2} + {s}*1], tmm2",
            "tilestored [{c3} + {s}*1], tmm3",
            c0 = in(reg) c,
            c1 = in(reg) c.add(16),
            c2 = in(reg) c.add(16 * NB),
            c3 = in(reg) c.add(16 * NB + 16),
            s = in(reg) NB * 4,
            options(nostack),
        );
    }
}
