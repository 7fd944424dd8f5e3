//! The average stage's checkpoint across a whole-pipeline restart. Bugs caught: a restarted
//! pipeline that forgets its windows (seq starts over at 1, the converged estimate is lost
//! until a new window converges), and a corrupt checkpoint that is trusted or kills the stage
//! instead of being set aside.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_dstcalib");

fn deploy(dir: &Path, prefix: &str) -> PathBuf {
    let path = dir.join("deploy.toml");
    std::fs::write(
        &path,
        format!(
            "[pipeline]\nrig = \"p\"\nprefix = \"{prefix}\"\nrun_dir = \"{}\"\nsource = \"synth:kitti-left,frames=60\"\n\
             init = \"reference+perturb:3,0.05\"\nseed = 2\n\
             [stages.ingest]\nargs = [\"--rate-hz\", \"10\", \"--loop\", \"--truth\"]\n\
             [stages.depth]\nargs = [\"--depth\", \"simulated:good\", \"--seed\", \"2\"]\n\
             [stages.average]\nargs = [\"--window\", \"10\"]\n",
            dir.join("run").display()
        ),
    )
    .unwrap();
    path
}

fn launch(deploy: &Path) -> Child {
    Command::new(BIN)
        .args(["launch", "--duration", "400", "--deploy"])
        .arg(deploy)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

fn result(run: &Path) -> Option<serde_json::Value> {
    serde_json::from_str(&std::fs::read_to_string(run.join("result.json")).ok()?).ok()
}

/// Waits until `result.json` satisfies `done` (panics after 300 s or if launch exits). Unloaded
/// the first converged window comes after ~35 s in the debug build (windows 1-4 of this drive
/// are refused for their spread); the solver runs at nice 10, so a loaded machine stretches it.
fn wait_for(child: &mut Child, run: &Path, what: &str, done: impl Fn(&serde_json::Value) -> bool) -> serde_json::Value {
    let t0 = Instant::now();
    loop {
        if let Some(r) = result(run).filter(|r| done(r)) {
            return r;
        }
        assert!(t0.elapsed() < Duration::from_secs(300), "{what}: not within 300 s: {:?}", result(run));
        assert!(child.try_wait().unwrap().is_none(), "launch ended while waiting for {what}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn stop(mut child: Child) -> String {
    dstcalib_runtime::sys::send_signal(child.id() as i32, dstcalib_runtime::sys::Signal::Term).unwrap();
    let _ = child.try_wait();
    let o = child.wait_with_output().unwrap();
    let out = format!("{}\n{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert_eq!(o.status.code(), Some(0), "{out}");
    out
}

fn latest_seq(r: &serde_json::Value) -> u64 {
    r["latest_window"]["seq"].as_u64().unwrap_or(0)
}

#[test]
fn a_restarted_pipeline_resumes_the_average_from_its_checkpoint() {
    let tmp = tempfile::tempdir().unwrap();
    let prefix = format!("dstcalib_t_{}_resume_", std::process::id());
    let deploy = deploy(tmp.path(), &prefix);
    let run = tmp.path().join("run");
    let checkpoint = run.join("average.checkpoint.json");

    let mut first = launch(&deploy);
    let r = wait_for(&mut first, &run, "a converged window", |r| r["state"] == "converged");
    let out = stop(first);
    let c: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&checkpoint).unwrap()).unwrap();
    let n = c["windows"].as_u64().unwrap();
    assert!(n >= latest_seq(&r), "checkpoint {c} behind the result {r}\n{out}");
    assert!(c["last_converged"].is_object(), "{c}");

    // Restarted: the checkpointed estimate comes back at once (long before a window of 10
    // frames could be solved), and the next window is n + 1, not 1.
    // (The old result.json would satisfy the wait below: only the new supervisor's counts.)
    std::fs::remove_file(run.join("result.json")).unwrap();
    let mut second = launch(&deploy);
    let t0 = Instant::now();
    let r = wait_for(&mut second, &run, "the resumed estimate", |r| latest_seq(r) == n);
    assert_eq!(r["state"], "converged", "{r}");
    assert!(r["latest_window"]["reason"].as_str().unwrap().contains("resumed from the checkpoint"), "{r}");
    eprintln!("resumed estimate in result.json {:.1} s after the restart", t0.elapsed().as_secs_f64());
    // While it runs: no shared memory of the pipeline is writable by other users (iceoryx2
    // without its dev_permissions feature creates owner-only segments; deploy/README.md).
    use std::os::unix::fs::PermissionsExt;
    let files = dstcalib_ipc::files_of_prefix(&prefix);
    assert!(files.len() > 5, "{files:?}");
    for f in &files {
        let mode = std::fs::metadata(f).map(|m| m.permissions().mode()).unwrap_or(0);
        assert_eq!(mode & 0o022, 0, "{} is group/world-writable ({mode:o})", f.display());
    }
    let r = wait_for(&mut second, &run, "the first new window", |r| latest_seq(r) > n);
    assert_eq!(latest_seq(&r), n + 1, "{r}");
    let out = stop(second);
    let log = std::fs::read_to_string(run.join("status/average.log")).unwrap();
    assert!(log.contains("resumed from the checkpoint"), "{log}\n{out}");
    let left = dstcalib_ipc::files_of_prefix(&prefix);
    assert!(left.is_empty(), "shared memory left behind: {left:?}");
}

#[test]
fn a_corrupt_checkpoint_is_set_aside_and_the_run_starts_from_init() {
    let tmp = tempfile::tempdir().unwrap();
    let prefix = format!("dstcalib_t_{}_corrupt_", std::process::id());
    let deploy = deploy(tmp.path(), &prefix);
    let run = tmp.path().join("run");
    std::fs::create_dir_all(&run).unwrap();
    let checkpoint = run.join("average.checkpoint.json");
    // A checkpoint cut short (as if written without the rename): must not be trusted.
    std::fs::write(&checkpoint, "{\"format\": \"dstcalib-average-checkpoint\", \"version\": 1, \"rig\": \"p\", \"win")
        .unwrap();
    let mut child = launch(&deploy);
    let r = wait_for(&mut child, &run, "the first window", |r| latest_seq(r) >= 1);
    assert_eq!(latest_seq(&r), 1, "{r}");
    let out = stop(child);
    let log = std::fs::read_to_string(run.join("status/average.log")).unwrap();
    assert!(log.contains("set aside") && log.contains("starting from --init"), "{log}\n{out}");
    let aside: Vec<String> = std::fs::read_dir(&run)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
        .filter(|n| n.starts_with("average.checkpoint.json.corrupt-"))
        .collect();
    assert_eq!(aside.len(), 1, "{aside:?}");
    // ... and a good checkpoint replaced it after the window.
    let c: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&checkpoint).unwrap()).unwrap();
    assert!(c["windows"].as_u64().unwrap() >= 1, "{c}");
    assert_eq!(r["restarts"]["average"], 0, "{r}");
}
