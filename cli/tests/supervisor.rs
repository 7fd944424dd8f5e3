//! The supervisor (`dstcalib run` / `launch`): kill -9 of each stage mid-run. Bugs caught: a
//! dead stage that is not restarted, a restarted stage that cannot reattach to the shared
//! memory its dead predecessor left (stale ports, a seq that starts over, a vanished
//! extrinsic publisher), a run that no longer converges after a restart, and a result file a
//! reader can catch half-written.

use dstcalib_runtime::sys::{send_signal, Signal};
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_dstcalib");

fn status(dir: &Path, stage: &str) -> Option<serde_json::Value> {
    serde_json::from_str(&std::fs::read_to_string(dir.join("status").join(format!("{stage}.json"))).ok()?).ok()
}

/// Reads `result.json` as fast as it can until stopped; counts reads and torn reads.
fn watch_result(path: std::path::PathBuf, stop: Arc<AtomicBool>) -> std::thread::JoinHandle<(u64, u64)> {
    std::thread::spawn(move || {
        let (mut reads, mut torn) = (0, 0);
        while !stop.load(Ordering::Relaxed) {
            if let Ok(text) = std::fs::read_to_string(&path) {
                reads += 1;
                if serde_json::from_str::<serde_json::Value>(&text).is_err() {
                    torn += 1;
                }
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        (reads, torn)
    })
}

/// Kills `stage` with SIGKILL once it is busy (`field` >= `after` in its status file), and
/// checks that the run restarts it and still converges, with an intact result file.
fn kill_and_recover(stage: &str, field: &str, after: u64) {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("run");
    let json = tmp.path().join("run.json");
    let prefix = format!("dstcalib_t_{}_kill_{stage}_", std::process::id());
    let mut child = Command::new(BIN)
        .args(["run", "--duration", "170", "--prefix", &prefix, "--json"])
        .arg(&json)
        .arg("--out")
        .arg(&dir)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let watcher = watch_result(dir.join("result.json"), stop.clone());
    let killed = Arc::new(AtomicU64::new(0));
    let t0 = Instant::now();
    loop {
        assert!(t0.elapsed() < Duration::from_secs(120), "{stage} never reached {field} >= {after}");
        assert!(child.try_wait().unwrap().is_none(), "run ended before {stage} was killed");
        if let Some(v) = status(&dir, stage) {
            if v["stage"][field].as_u64().unwrap_or(0) >= after {
                let pid = v["pid"].as_u64().unwrap() as i32;
                // A pid the stage wrote itself, a child of our child.
                send_signal(pid, Signal::Kill).unwrap_or_else(|e| panic!("kill -9 {pid}: {e}"));
                killed.store(pid as u64, Ordering::Relaxed);
                break;
            }
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let o = child.wait_with_output().unwrap();
    stop.store(true, Ordering::Relaxed);
    let (reads, torn) = watcher.join().unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(0), "run did not converge after {stage} was killed:\n{stdout}\n{stderr}");
    assert!(stdout.contains(&format!("{stage} restarted")), "{stdout}");
    let (exited, first_window) = (stdout.find(&format!("{stage} exited")), stdout.find("window   1"));
    assert!(exited.unwrap() < first_window.unwrap(), "the kill came after the first result: {stdout}");
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert!(v["restarts"][stage].as_u64().unwrap() >= 1, "{v}");
    let new_pid = v["stages"][stage]["pid"].as_u64().unwrap();
    assert_ne!(new_pid, killed.load(Ordering::Relaxed), "the status is still the dead process's");
    assert!(v["converged"].as_bool().unwrap(), "{v}");
    // The default pathway runs the learned module in infer: the stage (restarted or not) ran
    // it on the frames it took, and the run says so.
    assert_eq!(v["pathway"], "pe-sb-star", "{v}");
    let learned = &v["stages"]["infer"]["learned"];
    assert!(learned["frames_corrected"].as_u64().unwrap_or(0) > 0, "the infer stage ran no module: {v}");
    assert!(v["sb_ms_per_frame"].as_f64().is_some_and(|ms| ms > 0.0), "{v}");
    let (e_r, e_r0) = (v["e_r_deg"].as_f64().unwrap(), v["initial_e_r_deg"].as_f64().unwrap());
    // The restarted stage sees other frames of the looped stream than an undisturbed run
    // (0.239°); windows of those frames have converged between 0.2° and 0.6° here.
    assert!(e_r < 0.6 * e_r0, "e_r {e_r} from {e_r0}");
    assert!(v["e_t_m"].as_f64().unwrap() < 0.05, "{v}");
    assert!(reads > 10, "result.json read {reads} times only");
    assert_eq!(torn, 0, "{torn} of {reads} reads of result.json did not parse");
    let result: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("result.json")).unwrap()).unwrap();
    assert_eq!(result["state"], "converged", "{result}");
    assert!(result["restarts"][stage].as_u64().unwrap() >= 1, "{result}");
    let left = dstcalib_ipc::files_of_prefix(&prefix);
    assert!(left.is_empty(), "shared memory left behind: {left:?}");
}

#[test]
fn kill_ingest_mid_run_restarts_and_converges() {
    kill_and_recover("ingest", "sent", 5);
}

#[test]
fn kill_depth_mid_run_restarts_and_converges() {
    kill_and_recover("depth", "sent", 5);
}

#[test]
fn kill_refine_mid_run_restarts_and_converges() {
    kill_and_recover("refine", "sent", 5);
}

#[test]
fn kill_infer_mid_run_restarts_and_converges() {
    kill_and_recover("infer", "sent", 5);
}

#[test]
fn kill_average_mid_window_restarts_and_converges() {
    // The stage beats once a second; its first beat after frames arrived comes long before
    // the first window is solved (~10-30 s in a debug build), so the kill lands in the first
    // window (collecting or solving), before any result.
    kill_and_recover("average", "received", 3);
}

fn launch_err(deploy: &str) -> String {
    let tmp = tempfile::tempdir().unwrap();
    let p = tmp.path().join("deploy.toml");
    std::fs::write(&p, deploy).unwrap();
    let o = Command::new(BIN).args(["launch", "--deploy"]).arg(&p).output().unwrap();
    assert_eq!(o.status.code(), Some(1));
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn bad_deploy_files_are_refused_with_the_field_to_fix() {
    let base = "[pipeline]\nrun_dir = \"r\"\ninit = \"reference\"\nsource = \"synth:kitti-left\"\n\
                [stages.depth]\nargs = [\"--depth\", \"simulated:good\"]\n";
    let e = launch_err(&format!("{base}[stages.fuse]\nargs = []\n"));
    assert!(e.contains("[stages.fuse]: no such stage"), "{e}");
    let e = launch_err(&format!("{base}[stages.refine]\nargs = [\"--init\", \"x\"]\n"));
    assert!(e.contains("--init is set by the supervisor"), "{e}");
    let e = launch_err("[pipeline]\nrun_dir = \"r\"\ninit = \"reference\"\n");
    assert!(e.contains("no source"), "{e}");
    let e = launch_err(&format!("{base}[supervisor]\nheartbeat_timeout_s = -1\n"));
    assert!(e.contains("heartbeat_timeout_s"), "{e}");
    let e = launch_err(&format!("{base}[stages.average]\nargs = [\"--windw\", \"10\"]\n"));
    assert!(e.contains("[stages.average] args: unexpected argument '--windw'"), "{e}");
    let e = launch_err(&format!("{base}[stages.refine]\nheartbeat_timeout_s = nan\n"));
    assert!(e.contains("[stages.refine] heartbeat_timeout_s = NaN"), "{e}");
    let e = launch_err(&format!("{base}[supervisor]\nheartbeat = 3\n"));
    assert!(e.contains("unknown field"), "{e}");
}

#[test]
fn a_prefix_in_use_by_another_pipeline_is_refused() {
    let prefix = format!("dstcalib_t_{}_busy_", std::process::id());
    let other = dstcalib_ipc::IpcNode::new(&prefix, "ingest", "x").unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let p = tmp.path().join("deploy.toml");
    std::fs::write(
        &p,
        format!(
            "[pipeline]\nprefix = \"{prefix}\"\nrun_dir = \"{}\"\ninit = \"reference\"\nsource = \"synth:kitti-left\"\n\
             [stages.depth]\nargs = [\"--depth\", \"simulated:good\"]\n",
            tmp.path().join("run").display()
        ),
    )
    .unwrap();
    let o = Command::new(BIN).args(["launch", "--deploy"]).arg(&p).output().unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(e.contains("is in use by 1 live node(s): ingest"), "{e}");
    assert!(!tmp.path().join("run/status/average.json").exists(), "a stage was started anyway");
    drop(other);
    let _ = dstcalib_ipc::cleanup_prefix(&prefix);
}

/// `launch` on a deploy whose heartbeat limit (`LIMIT_S`) is shorter than a 40-frame window
/// solve (5.2 s in the debug build on a fast machine, 10-40 s on slower ones; the
/// stage beats every second, so the limit still leaves an idle loop its margin). Bug caught: a
/// stage that stops beating while it works (the average stage solving on its receive thread) is
/// taken for hung and killed in a loop.
#[test]
fn launch_keeps_a_busy_average_stage_alive_and_publishes_its_result() {
    const LIMIT_S: f64 = 2.5;
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    let prefix = format!("dstcalib_t_{}_launch_", std::process::id());
    let deploy = tmp.path().join("deploy.toml");
    std::fs::write(
        &deploy,
        format!(
            "[pipeline]\nrig = \"l\"\nprefix = \"{prefix}\"\nrun_dir = \"{}\"\nsource = \"synth:kitti-left,frames=60\"\n\
             init = \"reference+perturb:3,0.05\"\nseed = 2\n\
             [stages.ingest]\nargs = [\"--rate-hz\", \"10\", \"--loop\", \"--truth\"]\n\
             [stages.depth]\nargs = [\"--depth\", \"simulated:good\", \"--seed\", \"2\"]\n\
             [stages.average]\nargs = [\"--window\", \"40\"]\nheartbeat_timeout_s = {LIMIT_S}\n",
            run.display()
        ),
    )
    .unwrap();
    let mut child = Command::new(BIN)
        .args(["launch", "--duration", "150", "--deploy"])
        .arg(&deploy)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    let result = run.join("result.json");
    loop {
        let r: Option<serde_json::Value> =
            std::fs::read_to_string(&result).ok().and_then(|t| serde_json::from_str(&t).ok());
        // A window may be refused (the simulated depth's bad regions can spread the per-frame
        // estimates); wait for one that converged.
        if r.as_ref().is_some_and(|r| r["windows"].as_u64().unwrap_or(0) >= 1 && r["state"] != "not converged")
            || t0.elapsed() > Duration::from_secs(140)
        {
            break;
        }
        assert!(child.try_wait().unwrap().is_none(), "launch ended early");
        std::thread::sleep(Duration::from_millis(200));
    }
    // SIGTERM to our own child: the supervisor stops the stages in order.
    send_signal(child.id() as i32, Signal::Term).unwrap();
    let o = child.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert_eq!(o.status.code(), Some(0), "{stdout}\n{}", String::from_utf8_lossy(&o.stderr));
    assert!(stdout.contains("stopping (signal)"), "{stdout}");
    let r: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&result).unwrap()).unwrap();
    assert!(r["windows"].as_u64().unwrap() >= 1, "no window within 140 s: {r}");
    for (stage, n) in r["restarts"].as_object().unwrap() {
        assert_eq!(n.as_u64(), Some(0), "{stage} was restarted (taken for hung?): {stdout}");
    }
    // The claim is only exercised if a solve outlasted the limit (30-frame windows took
    // ~3-8 s each in the debug build depending on the machine, which made
    // the old 4 s limit untestable there; 10-frame ones ~2 s once the MI searches sampled points).
    let avg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("status/average.json")).unwrap()).unwrap();
    let busy = avg["stage"]["busy_s"].as_f64().unwrap();
    let windows = avg["stage"]["sent"].as_u64().unwrap().max(1) as f64;
    eprintln!("average solves: {busy:.1} s for {windows} window(s)");
    assert!(
        busy / windows > LIMIT_S,
        "solves took {busy:.1} s for {windows} window(s): faster than the {LIMIT_S} s limit, nothing tested"
    );
    assert_ne!(r["state"], "not converged", "{r}");
    let e = r["error_vs_reference"]["e_r_deg"].as_f64().unwrap();
    assert!(e < r["initial_error_vs_reference"]["e_r_deg"].as_f64().unwrap(), "{r}");
    let left = dstcalib_ipc::files_of_prefix(&prefix);
    assert!(left.is_empty(), "shared memory left behind: {left:?}");
}

/// The paused ingest (a debugger, a cgroup freeze): after a 3 s SIGSTOP of `ingest` once the
/// stream has converged, later windows must converge again. Bug caught: the 150-s soak's
/// seventh fault, a 3 s SIGSTOP of ingest, after which no window converged within 300 s (its
/// stamp gap and catch-up burst; ingest now paces itself on its WaitSet's tick).
#[test]
fn a_paused_ingest_resumes_and_the_stream_converges_again() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("run");
    let prefix = format!("dstcalib_t_{}_pause_ingest_", std::process::id());
    let child = Command::new(BIN)
        .args(["run", "--duration", "400", "--no-exit-on-converge", "--prefix", &prefix, "--out"])
        .arg(&dir)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let result = || -> Option<serde_json::Value> {
        serde_json::from_str(&std::fs::read_to_string(dir.join("result.json")).ok()?).ok()
    };
    let converged_windows = |r: &serde_json::Value| {
        (r["latest_window"]["state"] == "converged").then(|| r["windows"].as_u64().unwrap_or(0))
    };
    let wait = |what: &str, limit: Duration, ok: &dyn Fn(&serde_json::Value) -> bool| {
        let t0 = Instant::now();
        loop {
            if result().is_some_and(|r| ok(&r)) {
                return;
            }
            assert!(t0.elapsed() < limit, "{what} within {limit:?}: {:?}", result());
            std::thread::sleep(Duration::from_millis(200));
        }
    };
    wait("a first converged window", Duration::from_secs(300), &|r| converged_windows(r).is_some());
    let pid = status(&dir, "ingest").unwrap()["pid"].as_u64().unwrap() as i32;
    send_signal(pid, Signal::Stop).unwrap();
    std::thread::sleep(Duration::from_secs(3));
    send_signal(pid, Signal::Cont).unwrap();
    let resumed_at = result().unwrap()["windows"].as_u64().unwrap();
    // Two windows of frames after the pause (each takes 1 s of frames and a solve).
    wait("a converged window after the pause", Duration::from_secs(300), &|r| {
        converged_windows(r).is_some_and(|w| w >= resumed_at + 2)
    });
    assert_eq!(
        status(&dir, "ingest").unwrap()["pid"].as_u64().unwrap() as i32,
        pid,
        "ingest was restarted, not resumed"
    );
    send_signal(child.id() as i32, Signal::Term).unwrap();
    let o = child.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(!stdout.contains("ingest exited"), "{stdout}");
    let left = dstcalib_ipc::files_of_prefix(&prefix);
    assert!(left.is_empty(), "shared memory left behind: {left:?}");
}
