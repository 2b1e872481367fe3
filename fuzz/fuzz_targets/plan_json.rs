#![no_main]
//! libFuzzer target: `drama::cli::fuzz::targets::plan_json`.
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let _ = drama::cli::fuzz::targets::plan_json(data);
});
