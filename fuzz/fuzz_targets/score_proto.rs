#![no_main]
//! libFuzzer target: `drama::cli::fuzz::targets::score_proto`.
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let _ = drama::cli::fuzz::targets::score_proto(data);
});
