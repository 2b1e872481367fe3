//! Whether the linked JPEG decoder (libjpeg-turbo inside MozJPEG, built by `mozjpeg-sys`) has its SIMD kernels.
//!
//! `mozjpeg-sys` builds the SIMD IDCT, upsampling and colour conversion only when `nasm` is on the PATH at the
//! time its build script runs, and otherwise links `jsimd_none.c` with a warning that cargo hides. The pixels are
//! the same either way, but the plain C decoder makes the features stage about a third slower, and a cached
//! build script keeps that state after `nasm` is installed (`cargo clean -p mozjpeg-sys` rebuilds it). So the
//! state is probed at run time, logged by the server, reported by `drama bench features` and `drama_build_info`,
//! and required by a test where CI installs `nasm`.

use std::os::raw::c_int;

unsafe extern "C" {
    /// libjpeg-turbo's own capability query (`jsimd.c`, or `jsimd_none.c`, which always answers 0). It
    /// initialises its CPU detection once (idempotent) and reads no argument.
    fn jsimd_can_idct_islow() -> c_int;
}

/// True when the linked decoder runs the SIMD ISLOW inverse DCT (the one NAVSIM's decoder settings use) on
/// this CPU; false when it was built without SIMD or the CPU lacks the instructions it needs.
pub fn available() -> bool {
    // SAFETY: a C function with no arguments and no preconditions, defined by the statically linked libjpeg-turbo
    // in both of its builds (SIMD or not), so the symbol always resolves. It reads CPUID and, once per thread,
    // the `JSIMD_FORCE*` / `JSIMD_NOHUFFENC` environment variables with `getenv`, caching the answer in a
    // thread-local int; the one hazard, a `getenv` racing a `setenv` in another thread, is the same one every
    // JPEG decode already carries, and this program sets no environment variables after start-up.
    unsafe { jsimd_can_idct_islow() != 0 }
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_probe_answers_and_ci_builds_with_simd() {
        let on = super::available();
        // The answer is stable across calls.
        assert_eq!(on, super::available());
        // `.ci/run` installs nasm before building, and sets this: there the SIMD decoder must be linked.
        if std::env::var("DRAMA_REQUIRE_JPEG_SIMD").is_ok_and(|v| v == "1") {
            assert!(on, "libjpeg-turbo was built without SIMD (nasm missing when mozjpeg-sys was built?)");
        }
    }
}
