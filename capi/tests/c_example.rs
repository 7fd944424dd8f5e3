//! The C ABI end to end: `capi/examples/feed_kitti.c`, compiled with gcc against
//! `dstcalib_capi.h` and the cdylib, feeds real KITTI frames (the shared drive) into a
//! running pipeline (`dstcalib launch`, ingest disabled: the C program is the external stack)
//! and prints the calibration it gets back. Bugs caught: an ABI that does not link or whose
//! loans do not reach the stages (layout, seq pairing, notifications), samples the stages
//! reject, and an estimate that never comes back to the C side.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const CRATE: &str = env!("CARGO_MANIFEST_DIR");

/// target/<profile>/: where cargo put this test's binary's parent and the libraries.
fn target_dir() -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    exe.parent().unwrap().parent().unwrap().to_path_buf()
}

fn data_dir() -> Option<PathBuf> {
    match std::env::var_os("DSTCALIB_DATA") {
        // A relative path is meant from the workspace root (the README's test command).
        Some(d) => Some(PathBuf::from(CRATE).join("..").join(d)),
        None if std::env::var_os("DSTCALIB_SKIP_REAL_DATA").is_some() => {
            eprintln!("NOT RUN: the C example needs real data (DSTCALIB_DATA unset, DSTCALIB_SKIP_REAL_DATA set)");
            None
        }
        None => panic!("the C example needs the shared real data: set DSTCALIB_DATA=../shared/data"),
    }
}

fn write_ppm(path: &Path, w: u32, h: u32, rgb: &[u8]) {
    let mut bytes = format!("P6\n{w} {h}\n255\n").into_bytes();
    bytes.extend_from_slice(rgb);
    std::fs::write(path, bytes).unwrap();
}

#[test]
fn c_example_feeds_kitti_into_the_pipeline_and_reads_the_calibration_back() {
    let Some(data) = data_dir() else { return };
    let data = std::fs::canonicalize(data).unwrap();
    let target = target_dir();
    // Cargo builds every crate type of the library for this test, into deps/ (only a direct
    // `cargo build -p dstcalib_capi` copies them up). No nested cargo build here: its feature
    // set differs from the workspace test build's and would rebuild tract and relink the
    // `dstcalib` binary under the other tests' feet.
    let deps = target.join("deps");
    let lib = deps.join("libdstcalib_capi.so");
    let bin = target.join("dstcalib");
    assert!(lib.exists(), "{} not built", lib.display());
    assert!(
        bin.exists(),
        "{} not built: run this test with the workspace (cargo nextest run --workspace)",
        bin.display()
    );
    assert!(deps.join("libdstcalib_capi.a").exists(), "the staticlib was not built");
    let tmp = tempfile::tempdir().unwrap();

    // The C program, as a user would build it.
    let exe = tmp.path().join("feed_kitti");
    let o = Command::new("gcc")
        .args(["-std=c11", "-Wall", "-Wextra", "-Werror", "-O2"])
        .arg(format!("-I{CRATE}/include"))
        .arg(format!("-I{CRATE}/../ipc_schemas/include"))
        .arg(format!("{CRATE}/examples/feed_kitti.c"))
        .arg(format!("-L{}", deps.display()))
        .arg("-ldstcalib_capi")
        .arg(format!("-Wl,-rpath,{}", deps.display()))
        .arg("-o")
        .arg(&exe)
        .output()
        .unwrap();
    assert!(o.status.success(), "gcc: {}", String::from_utf8_lossy(&o.stderr));
    // The staticlib links too (what a C++ stack that ships one binary uses): link only.
    let o = Command::new("gcc")
        .args(["-std=c11", "-O2"])
        .arg(format!("-I{CRATE}/include"))
        .arg(format!("-I{CRATE}/../ipc_schemas/include"))
        .arg(format!("{CRATE}/examples/feed_kitti.c"))
        .arg(deps.join("libdstcalib_capi.a"))
        .args(["-lpthread", "-ldl", "-lm", "-lrt", "-lgcc_s", "-lc"])
        .arg("-o")
        .arg(tmp.path().join("feed_kitti_static"))
        .output()
        .unwrap();
    assert!(o.status.success(), "gcc (static): {}", String::from_utf8_lossy(&o.stderr));

    // KITTI frames as the C side reads them: the velodyne .bin as is, the image as PPM.
    let n = 20;
    let source =
        dstcalib::sources::open_source(&format!("kitti-raw:{}", data.join("kitti_raw_2011_09_26").display()), None)
            .unwrap();
    let frames = tmp.path().join("frames");
    std::fs::create_dir_all(&frames).unwrap();
    let mut camera = None;
    let mut reference = None;
    for i in 0..n {
        let f = dstcalib::calibrate::SensorFrame::load(source.as_ref(), i).unwrap();
        let bytes: Vec<u8> =
            f.points.iter().flat_map(|p| [p.x, p.y, p.z, p.intensity]).flat_map(f32::to_le_bytes).collect();
        std::fs::write(frames.join(format!("{i:010}.bin")), bytes).unwrap();
        write_ppm(&frames.join(format!("{i:010}.ppm")), f.image.width(), f.image.height(), f.image.as_raw());
        camera = Some(f.camera);
        reference = f.reference;
    }
    let cam = camera.unwrap();
    let reference = reference.expect("the KITTI drive has a reference extrinsic");

    // The initial guess: the reference turned by 1.5° about a tilted axis.
    let axis = nalgebra::Unit::new_normalize(nalgebra::Vector3::new(0.3, 1.0, -0.4));
    let turn = nalgebra::UnitQuaternion::from_axis_angle(&axis, 1.5f64.to_radians());
    let init = dstcalib::geometry::Se3::from_parts(turn * reference.rotation(), reference.translation());
    let init_path = tmp.path().join("init.txt");
    let rows: Vec<String> = init
        .to_rows()
        .iter()
        .take(3)
        .map(|r| r.iter().map(|v| format!("{v:.12}")).collect::<Vec<_>>().join(" "))
        .collect();
    std::fs::write(&init_path, rows.join("\n") + "\n").unwrap();

    // The pipeline without ingest: the C program is the external stack.
    let prefix = format!("dstcalib_t_{}_capi_", std::process::id());
    let run_dir = tmp.path().join("run");
    let deploy = tmp.path().join("deploy.toml");
    let model = data.join("../models/mobile_pydnet_kitti.onnx");
    let card = PathBuf::from(CRATE).join("../tests/fixtures/pydnet_card.toml");
    std::fs::write(
        &deploy,
        format!(
            "[pipeline]\nrig = \"c-front\"\nprefix = \"{prefix}\"\nrun_dir = \"{}\"\ninit = \"{}\"\n\
             [stages.ingest]\nenabled = false\n\
             [stages.depth]\nargs = [\"--depth-model\", \"{}\", \"--model-card\", \"{}\"]\n\
             [stages.average]\nargs = [\"--window\", \"10\"]\n",
            run_dir.display(),
            init_path.display(),
            model.display(),
            card.display()
        ),
    )
    .unwrap();
    let mut launch = Command::new(&bin)
        .args(["launch", "--deploy"])
        .arg(&deploy)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // The depth stage loads and optimises PyDNet before it subscribes.
    let t0 = Instant::now();
    while !run_dir.join("status/depth.json").exists() {
        assert!(t0.elapsed() < Duration::from_secs(120), "the depth stage never started");
        assert!(launch.try_wait().unwrap().is_none(), "launch ended early");
        std::thread::sleep(Duration::from_millis(100));
    }
    std::thread::sleep(Duration::from_millis(500));

    // The library it was linked with (its rpath), not whatever an older build left in the
    // directories cargo puts on LD_LIBRARY_PATH, which outranks the rpath.
    let o = Command::new(&exe)
        .env_remove("LD_LIBRARY_PATH")
        .arg(&prefix)
        .arg("c-front")
        .arg(&frames)
        .arg(n.to_string())
        // 1 Hz: the depth stage keeps the latest image only, and in debug builds beside another
        // busy test it took ~0.9 s a frame; at 3 Hz it kept 9 of 20 and the 10-frame window
        // never filled (the C side then timed out). At 1 Hz a window fills up to ~2 s a frame.
        .arg("1")
        .args([cam.fx, cam.fy, cam.cx, cam.cy].map(|v| v.to_string()))
        .arg("400")
        .output()
        .unwrap();
    // SAFETY: SIGTERM to our own child.
    unsafe { libc_kill(launch.id() as i32, 15) };
    let lo = launch.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    let log = format!(
        "C stdout:\n{stdout}\nC stderr:\n{}\nlaunch:\n{}\n{}",
        String::from_utf8_lossy(&o.stderr),
        String::from_utf8_lossy(&lo.stdout),
        String::from_utf8_lossy(&lo.stderr)
    );
    assert_eq!(o.status.code(), Some(0), "{log}");
    assert!(stdout.contains(&format!("sent {n} frames")), "{log}");
    assert!(stdout.contains("window 1 "), "{log}");
    // The deploy's default pathway runs the learned module: the C side reads its window
    // estimate from calib/paths (a unit quaternion, every frame of the window estimated).
    assert!(stdout.contains("learned window 1 frames 10 "), "{log}");
    let line = |key: &str| -> Vec<f64> {
        let l = stdout.lines().find(|l| l.starts_with(key)).unwrap_or_else(|| panic!("{key}: {log}"));
        l.split_whitespace().skip(1).map(|v| v.parse().unwrap()).collect()
    };
    let lq = line("learned_quaternion_wxyz");
    assert!((lq.iter().map(|v| v * v).sum::<f64>() - 1.0).abs() < 1e-6, "{log}");
    let q = line("quaternion_wxyz");
    let t = line("translation_m");
    assert!((q.iter().map(|v| v * v).sum::<f64>() - 1.0).abs() < 1e-6, "{log}");
    let got = dstcalib::geometry::Se3::from_quaternion_wxyz(
        [q[0], q[1], q[2], q[3]],
        nalgebra::Vector3::new(t[0], t[1], t[2]),
    );
    let e = dstcalib::metrics::extrinsic_error(&got, &reference);
    let e0 = dstcalib::metrics::extrinsic_error(&init, &reference);
    eprintln!(
        "C side got: {} (e_r {:.3}° from {:.3}°, e_t {:.3} m)",
        stdout.lines().nth(1).unwrap_or(""),
        e.e_r_deg,
        e0.e_r_deg,
        e.e_t_m
    );
    if stdout.contains(" converged ") {
        assert!(e.e_r_deg < e0.e_r_deg, "published as converged but worse: {log}");
    }
    // Every sample the C side sent was valid: none rejected by the stages it feeds.
    for stage in ["depth", "refine", "average"] {
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(run_dir.join(format!("status/{stage}.json"))).unwrap())
                .unwrap();
        assert_eq!(v["stage"]["rejected"], 0, "{stage} rejected C samples: {v}");
        assert!(v["stage"]["received"].as_u64().unwrap() >= 10, "{stage}: {v}");
    }
    let left = dstcalib_ipc::files_of_prefix(&prefix);
    assert!(left.is_empty(), "shared memory left behind: {left:?}");
}

extern "C" {
    #[link_name = "kill"]
    fn libc_kill(pid: i32, sig: i32) -> i32;
}
