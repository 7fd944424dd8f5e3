//! The iceoryx2 transport lives in its own crate (`dstcalib_ipc`, beside `ipc_schemas`) so
//! the C ABI library (`capi/`) links it without the rest of dstcalib (tract, the method).
pub use dstcalib_ipc::*;
