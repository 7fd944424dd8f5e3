#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| dstcalib_runtime::fuzz::model_card(data));
