#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| dstcalib::cli::fuzz::rig_toml(data));
