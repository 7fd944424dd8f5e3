//! The allocator policy every dstcalib process sets (`dstcalib::allocator`): a frame's large
//! buffers, freed and allocated again, reuse the same pages instead of faulting in new ones.
//! Its own binary: the policy is process-wide.

/// Minor page faults of this process so far.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn minor_faults() -> i64 {
    let mut u = std::mem::MaybeUninit::<libc::rusage>::zeroed();
    // SAFETY: getrusage writes the struct it is given.
    let rc = unsafe { libc::getrusage(libc::RUSAGE_SELF, u.as_mut_ptr()) };
    assert_eq!(rc, 0);
    // SAFETY: initialised by getrusage above.
    unsafe { u.assume_init() }.ru_minflt
}

#[cfg(all(target_os = "linux", target_env = "gnu"))]
/// A frame's worth of large buffers (three 4 MiB tensors, as PyDNet's), each written through
/// (a page is only faulted in when touched), then all freed.
fn one_frame() {
    let bufs: Vec<Vec<u8>> = (0..3)
        .map(|i| {
            let mut v = Vec::<u8>::with_capacity(4 << 20);
            v.resize(4 << 20, i as u8 + 1);
            v
        })
        .collect();
    std::hint::black_box(&bufs);
}

/// Faults per frame over `frames` frames, after two warm-up frames.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn faults_per_frame(frames: i64) -> i64 {
    one_frame();
    one_frame();
    let before = minor_faults();
    for _ in 0..frames {
        one_frame();
    }
    (minor_faults() - before) / frames
}

/// Catches: the policy not applied, or applied with a parameter glibc ignores, so every frame
/// maps 12 MiB of fresh pages (3,072 faults; measured on PyDNet: 222 -> 157 ms per run).
#[test]
#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn freed_frame_buffers_are_reused_without_page_faults() {
    if std::env::var_os("MALLOC_MMAP_THRESHOLD_").is_some() || std::env::var_os("MALLOC_TRIM_THRESHOLD_").is_some() {
        eprintln!("MALLOC_*_THRESHOLD_ set in the environment: it decides, not the policy; nothing tested");
        return;
    }
    let default = faults_per_frame(20);
    if default < 1000 {
        // Transparent huge pages set to "always" (or another allocator) fault far less: the
        // defaults' cost this test exists for does not show, so it cannot tell.
        eprintln!("{default} page faults per frame with glibc's defaults: nothing to save here; nothing tested");
        return;
    }
    dstcalib::allocator::keep_freed_memory();
    let kept = faults_per_frame(20);
    eprintln!("page faults per frame: {default} with glibc's defaults, {kept} with the policy");
    // 3 x 4 MiB is 3,072 pages: a frame that faults in even a tenth of them is not reusing.
    assert!(kept < 300, "{kept} page faults per frame with the policy ({default} without)");
}
