#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| dstcalib::cli::fuzz::init_file(data));
