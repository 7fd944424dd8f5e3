#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| dstcalib_runtime::fuzz::ipc_headers(data));
