//! AMX tile kernels (Sapphire Rapids and later): the bf16 block GEMM on `tdpbf16ps`, and the
//! f32 block on operands split into bf16 pairs (three tile products per pair of tiles).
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
//!   `taps·k·32` values (`2·taps·k·32` for the split kernel, whose rows are `2·k` long: the
//!   check covers both parts). The tile store writes 4 tiles of 16 rows × 64 bytes into `acc`, which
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
        store_acc(acc);
    }
}

/// One split block ([`super::split_block`]): tiles 0-3 accumulate as in [`bf16_block`]; per
/// 32-long chunk of K, tiles 4-5 hold the high parts of the two A halves and 6-7 the high panel
/// tiles (4 products), then 6-7 the low panel tiles (hi·lo), then 4-5 the low A parts and 6-7
/// the high panel tiles again (lo·hi): 12 tile products on 10 tile loads.
pub(super) fn split_block(a: &BlockA<'_, Bf16>, panel: &[Bf16], acc: &mut [f32; MB * NB]) {
    ensure_configured();
    let lda_bytes = a.lda * 2;
    let kc_n = a.k / K_ALIGN;
    let ap = a.a.as_ptr();
    let bp = panel.as_ptr();
    // SAFETY: see the module comment: feature and permission checked, tile configuration
    // loaded on this thread, every address below bounds-checked by the caller (`a.k` past a
    // row's start is its low part, inside the checked `2·k`).
    unsafe {
        asm!("tilezero tmm0", "tilezero tmm1", "tilezero tmm2", "tilezero tmm3", options(nostack, nomem));
        for (t, &off) in a.taps.iter().enumerate() {
            let a0 = ap.add(a.base[0] + off);
            let a1 = ap.add(a.base[1] + off);
            for kc in 0..kc_n {
                let b = bp.add((t * kc_n + kc) * 4 * 512);
                asm!(
                    "tileloadd tmm4, [{a0} + {lda}*1]",
                    "tileloadd tmm5, [{a1} + {lda}*1]",
                    "tileloadd tmm6, [{bh0} + {s64}*1]",
                    "tileloadd tmm7, [{bh1} + {s64}*1]",
                    "tdpbf16ps tmm0, tmm4, tmm6",
                    "tdpbf16ps tmm1, tmm4, tmm7",
                    "tdpbf16ps tmm2, tmm5, tmm6",
                    "tdpbf16ps tmm3, tmm5, tmm7",
                    "tileloadd tmm6, [{bl0} + {s64}*1]",
                    "tileloadd tmm7, [{bl1} + {s64}*1]",
                    "tdpbf16ps tmm0, tmm4, tmm6",
                    "tdpbf16ps tmm1, tmm4, tmm7",
                    "tdpbf16ps tmm2, tmm5, tmm6",
                    "tdpbf16ps tmm3, tmm5, tmm7",
                    "tileloadd tmm4, [{l0} + {lda}*1]",
                    "tileloadd tmm5, [{l1} + {lda}*1]",
                    "tileloadd tmm6, [{bh0} + {s64}*1]",
                    "tileloadd tmm7, [{bh1} + {s64}*1]",
                    "tdpbf16ps tmm0, tmm4, tmm6",
                    "tdpbf16ps tmm1, tmm4, tmm7",
                    "tdpbf16ps tmm2, tmm5, tmm6",
                    "tdpbf16ps tmm3, tmm5, tmm7",
                    a0 = in(reg) a0.add(kc * K_ALIGN),
                    a1 = in(reg) a1.add(kc * K_ALIGN),
                    l0 = in(reg) a0.add(a.k + kc * K_ALIGN),
                    l1 = in(reg) a1.add(a.k + kc * K_ALIGN),
                    lda = in(reg) lda_bytes,
                    bh0 = in(reg) b,
                    bh1 = in(reg) b.add(512),
                    bl0 = in(reg) b.add(2 * 512),
                    bl1 = in(reg) b.add(3 * 512),
                    s64 = in(reg) 64usize,
                    options(nostack, readonly),
                );
            }
        }
        store_acc(acc);
    }
}

/// Stores tiles 0-3 into the 32 × 32 f32 block `acc`.
///
/// Safety: AMX usable with the tiles configured on this thread (module comment).
unsafe fn store_acc(acc: &mut [f32; MB * NB]) {
    let c = acc.as_mut_ptr();
    // SAFETY: the four 16 × 16 f32 tiles land at rows 0/16 and columns 0/16 of the 32 × 32
    // block, 128 bytes (NB f32) per row: all inside `acc`.
    unsafe {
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
