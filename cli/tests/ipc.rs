//! iceoryx2 between real processes: the bench's two-process hop, and schema gates.

use dstcalib_ipc::IpcNode;
use ipc_schemas::{ImageHeader, PointXYZI, ScanHeader, Stream, SCHEMA_VERSION};

fn prefix(test: &str) -> String {
    format!("dstcalib_t_{}_{test}_", std::process::id())
}

/// Bug caught: `bench ipc` not producing every size and transport the issue asks for (the
/// numbers themselves are benchmarks, not asserted here).
#[test]
fn bench_ipc_runs_two_processes_and_writes_its_json() {
    let tmp = tempfile::tempdir().unwrap();
    let json = tmp.path().join("ipc.json");
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_dstcalib"))
        .args(["bench", "ipc", "--samples", "20", "--interval-us", "200", "--json"])
        .arg(&json)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    for t in ["ipc", "socket"] {
        for size in ["8KB", "1MB", "8MB"] {
            for k in ["p50_us", "p99_us"] {
                assert!(v[t][size][k].as_f64().unwrap() > 0.0, "{t} {size} {k}: {v}");
            }
        }
    }
}

/// Bug caught: a process built against another layout (here: a different payload type on the
/// same service) reading samples it would misinterpret, instead of failing at open.
#[test]
fn a_mismatched_type_fails_at_service_open() {
    let p = prefix("mismatch");
    let a = IpcNode::new(&p, "a", "rig").unwrap();
    let _publisher = a.publisher::<ScanHeader, PointXYZI>(Stream::Scan, 1000).unwrap();
    let b = IpcNode::new(&p, "b", "rig").unwrap();
    let wrong = b.subscriber::<ImageHeader, PointXYZI>(Stream::Scan, 1000);
    let msg = wrong.err().expect("opening with another header type must fail").chain();
    assert!(msg.contains("IncompatibleTypes"), "{msg}");
    drop((_publisher, a, b));
    dstcalib_ipc::cleanup_prefix(&p).unwrap();
}

/// Bug caught: payload or header lost or altered on the way (the zero-copy path round trip).
#[test]
fn a_scan_crosses_intact() {
    let p = prefix("roundtrip");
    let a = IpcNode::new(&p, "a", "rig").unwrap();
    let b = IpcNode::new(&p, "b", "rig").unwrap();
    let sub = b.subscriber::<ScanHeader, PointXYZI>(Stream::Scan, 100).unwrap();
    let publisher = a.publisher::<ScanHeader, PointXYZI>(Stream::Scan, 100).unwrap();
    let pts: Vec<PointXYZI> = (0..100).map(|i| PointXYZI::new(i as f32, 1.0, 2.0, 0.5)).collect();
    let h = ScanHeader { schema_version: SCHEMA_VERSION, seq: 7, stamp_ns: 42, point_count: 100, ..Default::default() };
    assert_eq!(publisher.publish_copy(h, &pts).unwrap(), 1);
    let s = sub.receive().unwrap().expect("a sample");
    assert_eq!(*s.user_header(), h);
    assert_eq!(s.payload(), &pts[..]);
    assert_eq!(s.user_header().validate(s.payload().len()), Ok(()));
    assert!(publisher.publish_copy(h, &vec![PointXYZI::default(); 101]).is_err(), "beyond capacity");
    drop((s, sub, publisher, a, b));
    assert!(dstcalib_ipc::cleanup_prefix(&p).unwrap() > 0);
    let left = dstcalib_ipc::files_of_prefix(&p);
    assert!(left.is_empty(), "shared memory left behind: {left:?}");
}
