#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| dstcalib_runtime::fuzz::rig_toml(data));
