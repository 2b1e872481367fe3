#![no_main]
//! libFuzzer target: `drama::cli::fuzz::targets::navsim_case`.
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let _ = drama::cli::fuzz::targets::navsim_case(data);
});
