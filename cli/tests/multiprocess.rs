//! The five stage processes over iceoryx2 (the real binary, a unique prefix) against
//! single-process `calibrate` on the same frames, init and depth seed. Bug caught: a stage
//! process that reads a sample wrongly (header fields, pairing by seq, the fed-back extrinsic,
//! the truth layout) or loses frames on the way, which would change the window's result.

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_dstcalib");

struct Procs(Vec<Child>);

impl Drop for Procs {
    fn drop(&mut self) {
        for c in &mut self.0 {
            unsafe { libc_kill(c.id() as i32, 15) };
        }
        for c in &mut self.0 {
            let deadline = Instant::now() + Duration::from_secs(30);
            while c.try_wait().ok().flatten().is_none() && Instant::now() < deadline {
                std::thread::sleep(Duration::from_millis(20));
            }
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

extern "C" {
    #[link_name = "kill"]
    fn libc_kill(pid: i32, sig: i32) -> i32;
}

fn matrix(path: &Path, pointer: &str) -> [[f64; 4]; 4] {
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    serde_json::from_value(v.pointer(pointer).unwrap_or_else(|| panic!("{pointer} in {v}")).clone()).unwrap()
}

fn angle_deg(a: &[[f64; 4]; 4], b: &[[f64; 4]; 4]) -> (f64, f64) {
    let ra = nalgebra::Matrix3::from_fn(|i, j| a[i][j]);
    let rb = nalgebra::Matrix3::from_fn(|i, j| b[i][j]);
    let d = ra.transpose() * rb;
    let angle = ((d.trace() - 1.0) / 2.0).clamp(-1.0, 1.0).acos().to_degrees();
    let dt = ((a[0][3] - b[0][3]).powi(2) + (a[1][3] - b[1][3]).powi(2) + (a[2][3] - b[2][3]).powi(2)).sqrt();
    (angle, dt)
}

#[test]
fn stage_processes_match_single_process_calibrate() {
    let tmp = tempfile::tempdir().unwrap();
    let source = "synth:kitti-left,seed=3,frames=6";
    // The initial guess: the rig's reference, perturbed (2°, 5 cm), as 16 numbers.
    let reference = dstcalib::sources::open_source(source, None).unwrap().frame(0).unwrap().reference.unwrap();
    let delta =
        dstcalib::geometry::Se3::from_euler_zyx_deg([1.5, -1.0, 0.8], nalgebra::Vector3::new(0.04, -0.02, 0.03));
    let init = delta * reference.camera_from_lidar;
    let init_path = tmp.path().join("init.txt");
    let rows = init.to_rows();
    std::fs::write(&init_path, rows.iter().flatten().map(|v| format!("{v:.15}")).collect::<Vec<_>>().join(" "))
        .unwrap();

    let single = tmp.path().join("single");
    let o = Command::new(BIN)
        .args(["calibrate", "--source", source, "--depth", "simulated:good", "--seed", "7", "--frames", "6"])
        .arg("--init")
        .arg(format!("file:{}", init_path.display()))
        .arg("--out")
        .arg(&single)
        .output()
        .unwrap();
    assert!(matches!(o.status.code(), Some(0 | 3)), "{}", String::from_utf8_lossy(&o.stderr));

    let prefix = format!("dstcalib_t_{}_mp_", std::process::id());
    let status = tmp.path().join("status");
    let result = tmp.path().join("multi.json");
    let common = |c: &mut Command| {
        c.args(["--prefix", &prefix, "--rig", "t", "--status-dir"]).arg(&status);
    };
    let spawn = |name: &str, f: &dyn Fn(&mut Command)| {
        let mut c = Command::new(BIN);
        c.arg(name);
        f(&mut c);
        common(&mut c);
        let log = std::fs::File::create(tmp.path().join(format!("{name}.log"))).unwrap();
        c.stdout(Stdio::null()).stderr(log).spawn().unwrap()
    };
    let mut procs = Procs(Vec::new());
    procs.0.push(spawn("average", &|c| {
        // One window, decided as `calibrate` decides it (no cross-window confirmation, no
        // MI translation consensus).
        c.args(["--window", "6", "--single-window-translation", "--no-mi-translation", "--init"])
            .arg(&init_path)
            .arg("--out")
            .arg(&result);
    }));
    procs.0.push(spawn("infer", &|_| {}));
    procs.0.push(spawn("refine", &|c| {
        c.arg("--init").arg(&init_path);
    }));
    procs.0.push(spawn("depth", &|c| {
        c.args(["--depth", "simulated:good", "--seed", "7"]);
    }));
    std::thread::sleep(Duration::from_millis(500));
    // Slow enough that no stage skips a frame (latest-wins only drops when behind).
    procs.0.push(spawn("ingest", &|c| {
        c.args(["--source", source, "--rate-hz", "1", "--truth"]);
    }));
    let deadline = Instant::now() + Duration::from_secs(300);
    while !result.exists() {
        assert!(Instant::now() < deadline, "no result from the stage processes; logs in {}", tmp.path().display());
        for c in &mut procs.0 {
            if let Some(st) = c.try_wait().unwrap() {
                if !st.success() {
                    let logs: Vec<String> = ["ingest", "depth", "refine", "infer", "average"]
                        .iter()
                        .map(|n| {
                            format!(
                                "{n}: {}",
                                std::fs::read_to_string(tmp.path().join(format!("{n}.log"))).unwrap_or_default()
                            )
                        })
                        .collect();
                    panic!("a stage died ({st}):\n{}", logs.join("\n"));
                }
            }
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    drop(procs);
    let _ = dstcalib_ipc::cleanup_prefix(&prefix);
    // At 1 Hz nothing may be lost, skipped or rejected on the way (each stage's final status).
    for stage in ["ingest", "depth", "refine", "infer", "average"] {
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(status.join(format!("{stage}.json"))).unwrap()).unwrap();
        let st = &v["stage"];
        for k in ["lost", "skipped", "rejected"] {
            assert_eq!(st[k].as_u64(), Some(0), "{stage} {k}: {v}");
        }
    }
    let a = matrix(&single.join("result.json"), "/camera_from_lidar/matrix");
    let b = matrix(&result, "/report/camera_from_lidar/matrix");
    let (deg, m) = angle_deg(&a, &b);
    assert!(deg <= 0.05 && m <= 0.005, "multi-process differs from calibrate by {deg:.4}° / {m:.4} m");
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&result).unwrap()).unwrap();
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(single.join("result.json")).unwrap()).unwrap();
    assert_eq!(v["report"]["frames_used"], s["frames_used"], "frames lost between processes");
    assert_eq!(v["report"]["verdict"], s["verdict"]);
    // The report says what the wire published, not only the window's own verdict.
    let state = v["state"].as_str().unwrap_or_default();
    assert!(
        ["converged", "converged (estimate stands)", "degraded", "refused"].contains(&state),
        "state {state:?}: {v}"
    );
    assert!(v["published_reason"].as_str().is_some_and(|r| !r.is_empty()), "{v}");
}
