//! The process allocator's policy: keep freed memory for the next frame instead of returning it
//! to the kernel.
//!
//! Every frame allocates and frees the same large buffers: tract's per-node tensors (PyDNet's
//! are 0.5-4 MB each), its input and output tensors, the stages' frame-sized vectors. glibc's
//! malloc serves blocks above its mmap threshold with a fresh `mmap` and returns them on free,
//! and it trims the top of the heap once more than twice that threshold is free there. Both
//! mean the next frame touches new pages, and every page is a fault: the kernel zeroes 4 KiB
//! and maps it. Measured here (`examples/net_timing`, one thread, `/usr/bin/time` for the
//! faults):
//! - PyDNet, 192x640: 222-231 ms per run and ~7,100 page faults per run with glibc's defaults,
//!   157-160 ms and ~480 faults with the thresholds below;
//! - one 512^3 MatMul: 3.8-5.5 ms and 745 faults per run, against 3.0-3.1 ms and 8.
//!
//! onnxruntime keeps an arena for the same reason. The cost is that a process holds on to its
//! peak heap until it exits, which a stage that runs the same frame shape all day reaches in its
//! first frame anyway.

/// Blocks up to this size come from the heap, not from their own `mmap` (glibc up to 2.34
/// accepts at most 32 MiB on 64-bit; later ones have no limit).
pub const MMAP_THRESHOLD_BYTES: i32 = 32 << 20;
/// Free memory at the top of a heap is returned to the kernel only beyond this.
pub const TRIM_THRESHOLD_BYTES: i32 = 512 << 20;

/// Sets the policy above on glibc (a no-op elsewhere). Idempotent; call at the start of `main`,
/// before the first large allocation. The `MALLOC_MMAP_THRESHOLD_` and
/// `MALLOC_TRIM_THRESHOLD_` environment variables, when set, win (glibc's newer
/// `GLIBC_TUNABLES=glibc.malloc.*` does not: this overrides it). Limits: a thread's own arena
/// (glibc's 64 MiB heaps) is still given back whole once entirely free, so a worker thread
/// whose frame holds more than ~64 MiB at once can still fault; each arena keeps its own peak.
/// Says on stderr when glibc refuses a value.
#[allow(unsafe_code)]
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        let set = |env: &str, param: libc::c_int, value: libc::c_int| {
            if std::env::var_os(env).is_some() {
                return;
            }
            // SAFETY: mallopt only changes one of malloc's tuning parameters; it is thread-safe.
            if unsafe { libc::mallopt(param, value) } != 1 {
                eprintln!(
                    "dstcalib: glibc refused malloc parameter {param} = {value}; frames may fault in fresh pages"
                );
            }
        };
        set("MALLOC_MMAP_THRESHOLD_", libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES);
        set("MALLOC_TRIM_THRESHOLD_", libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES);
    }
}
