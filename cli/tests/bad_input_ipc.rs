//! An external publisher sending bad samples into running stage processes: a wrong schema
//! version, a point count beyond capacity, a slice shorter than its header says, NaN points,
//! absurd intrinsics. Bug caught: a stage that trusts a header (reads past a slice, divides
//! by a zero focal length) or dies on bad input instead of counting and rejecting it.

use dstcalib_ipc::IpcNode;
use ipc_schemas::{
    DepthHeader, ImageHeader, PointXYZI, ScanHeader, Stream, DEPTH_RELATIVE, MAX_SCAN_POINTS, SCHEMA_VERSION,
};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

extern "C" {
    fn kill(pid: i32, sig: i32) -> i32;
}

struct Proc(Child);
impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn spawn(args: &[&str], prefix: &str, status: &std::path::Path) -> Proc {
    let c = Command::new(env!("CARGO_BIN_EXE_dstcalib"))
        .args(args)
        .args(["--prefix", prefix, "--rig", "bad", "--status-dir"])
        .arg(status)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    Proc(c)
}

fn wait_for(status: &std::path::Path, stage: &str, what: impl Fn(&serde_json::Value) -> bool) -> serde_json::Value {
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let v = std::fs::read_to_string(status.join(format!("{stage}.json")))
            .ok()
            .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok());
        if let Some(v) = v {
            if what(&v) {
                return v;
            }
            assert!(Instant::now() < deadline, "{stage} status never matched: {v}");
        }
        assert!(Instant::now() < deadline, "{stage} wrote no status");
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn stop(mut p: Proc) -> std::process::ExitStatus {
    unsafe { kill(p.0.id() as i32, 15) };
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        if let Some(st) = p.0.try_wait().unwrap() {
            return st;
        }
        assert!(Instant::now() < deadline, "stage did not stop on SIGTERM");
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn scan(seq: u64, n: usize) -> ScanHeader {
    ScanHeader { schema_version: SCHEMA_VERSION, seq, point_count: n as u32, ..Default::default() }
}

#[test]
fn refine_counts_and_rejects_bad_scans_and_keeps_running() {
    let tmp = tempfile::tempdir().unwrap();
    let prefix = format!("dstcalib_t_{}_badref_", std::process::id());
    let init = tmp.path().join("init.txt");
    std::fs::write(&init, "0 -1 0 0  0 0 -1 0  1 0 0 0  0 0 0 1").unwrap();
    let status = tmp.path().join("status");
    let refine = spawn(&["refine", "--init", init.to_str().unwrap()], &prefix, &status);
    wait_for(&status, "refine", |_| true);
    let node = IpcNode::new(&prefix, "external", "bad").unwrap();
    let scans = node.publisher::<ScanHeader, PointXYZI>(Stream::Scan, 2000).unwrap();
    let rels = node.publisher::<DepthHeader, f32>(Stream::RelativeDepth, 64 * 32).unwrap();
    std::thread::sleep(Duration::from_millis(300));
    let good: Vec<PointXYZI> = (0..1000).map(|i| PointXYZI::new(5.0 + i as f32 * 0.01, 0.0, 0.0, 0.5)).collect();
    // 1: unknown schema version. 2: a point count beyond the capacity. 3: a slice shorter
    // than the header says.
    scans.publish_copy(ScanHeader { schema_version: 99, ..scan(1, 1000) }, &good).unwrap();
    scans.publish_copy(scan(2, MAX_SCAN_POINTS + 1), &good).unwrap();
    scans.publish_copy(scan(3, 1000), &good[..500]).unwrap();
    // 4: NaN points in a well-formed scan, found when its depth arrives.
    let mut nan = good.clone();
    nan[10].y = f32::NAN;
    scans.publish_copy(scan(4, 1000), &nan).unwrap();
    let rel = DepthHeader {
        seq: 4,
        width: 64,
        height: 32,
        kind: DEPTH_RELATIVE,
        fx: 50.0,
        fy: 50.0,
        cx: 32.0,
        cy: 16.0,
        ..Default::default()
    };
    rels.publish_copy(rel, &vec![0.5; 64 * 32]).unwrap();
    // 5: a depth map whose slice is shorter than width * height.
    rels.publish_copy(DepthHeader { seq: 5, ..rel }, &vec![0.5; 100]).unwrap();
    let v = wait_for(&status, "refine", |v| v["stage"]["rejected"].as_u64() >= Some(5));
    let rejects = v["stage"]["last_rejects"].to_string();
    for needle in ["schema_version 99", "exceeds the capacity", "payload holds 500", "not finite", "payload holds 100"]
    {
        assert!(rejects.contains(needle), "no reject mentions {needle:?}: {rejects}");
    }
    assert_eq!(v["stage"]["rejected"].as_u64(), Some(5), "{v}");
    // Still alive and it stops cleanly.
    drop((scans, rels, node));
    assert!(stop(refine).success());
    let _ = dstcalib_ipc::cleanup_prefix(&prefix);
}

#[test]
fn depth_rejects_absurd_images_and_keeps_running() {
    let tmp = tempfile::tempdir().unwrap();
    let prefix = format!("dstcalib_t_{}_baddepth_", std::process::id());
    let status = tmp.path().join("status");
    let depth = spawn(&["depth", "--depth", "simulated:good"], &prefix, &status);
    wait_for(&status, "depth", |_| true);
    let node = IpcNode::new(&prefix, "external", "bad").unwrap();
    let images = node.publisher::<ImageHeader, u8>(Stream::Image, 3 * 64 * 32).unwrap();
    std::thread::sleep(Duration::from_millis(300));
    let h = ImageHeader::rgb8(64, 32, 50.0, 50.0, 32.0, 16.0);
    let px = vec![128u8; 3 * 64 * 32];
    images.publish_copy(ImageHeader { fx: 0.0, ..h }, &px).unwrap();
    std::thread::sleep(Duration::from_millis(100));
    images.publish_copy(ImageHeader { encoding: 42, ..h }, &px).unwrap();
    std::thread::sleep(Duration::from_millis(100));
    images.publish_copy(ImageHeader { distortion: [0.1, 0.0, 0.0, 0.0, 0.0], ..h }, &px).unwrap();
    let v = wait_for(&status, "depth", |v| v["stage"]["rejected"].as_u64() >= Some(3));
    let rejects = v["stage"]["last_rejects"].to_string();
    for needle in ["positive focal lengths", "not RGB8", "distortion"] {
        assert!(rejects.contains(needle), "no reject mentions {needle:?}: {rejects}");
    }
    drop((images, node));
    assert!(stop(depth).success());
    let _ = dstcalib_ipc::cleanup_prefix(&prefix);
}

/// SIGSTOP then SIGCONT (a debugger, a cgroup freeze, a soak's pause). Bug caught: epoll_wait
/// returns EINTR after a stop, iceoryx2 reports that as `Interrupt`, and the stage took it for
/// Ctrl-C and exited 0 (found by `dstcalib soak`).
#[test]
fn a_stage_paused_and_continued_keeps_running() {
    let tmp = tempfile::tempdir().unwrap();
    let prefix = format!("dstcalib_t_{}_pause_", std::process::id());
    let status = tmp.path().join("status");
    let mut depth = spawn(&["depth", "--depth", "simulated:good"], &prefix, &status);
    wait_for(&status, "depth", |_| true);
    let pid = depth.0.id() as i32;
    for _ in 0..3 {
        unsafe { kill(pid, 19) }; // SIGSTOP
        std::thread::sleep(Duration::from_millis(300));
        unsafe { kill(pid, 18) }; // SIGCONT
        std::thread::sleep(Duration::from_millis(300));
    }
    std::thread::sleep(Duration::from_secs(1));
    assert!(depth.0.try_wait().unwrap().is_none(), "the stage exited after SIGSTOP/SIGCONT");
    // ... and it still stops on SIGTERM.
    assert!(stop(depth).success());
    let _ = dstcalib_ipc::cleanup_prefix(&prefix);
}
