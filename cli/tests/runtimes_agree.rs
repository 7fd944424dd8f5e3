//! The two runtimes of the same stages agree: one recorded stream through the threaded
//! pipeline (`dstcalib::pipeline`, crossbeam channels) and through the five processes over
//! iceoryx2 (`dstcalib launch`, the supervisor), both in lockstep, publishes the same sequence
//! of windows: the same states and the same extrinsics. Bugs caught: a policy that lives in one
//! runtime only (the published mean fed back in one, each window's own result in the other),
//! a stage process that configures its stage differently from the threads, a frame changed on
//! its way through shared memory, a window made of other frames.

use dstcalib::calibrate::CalibrateOptions;
use dstcalib::depth::DepthSource;
use dstcalib::extrinsic_file::parse_init;
use dstcalib::geometry::Se3;
use dstcalib::pipeline::{run_threads, PipelineConfig};
use dstcalib::stages::WindowState;
use dstcalib::transport::Policy;
use dstcalib_runtime::supervisor::{
    extrinsic_se3, Deploy, Event, PipelineSection, StageSection, Supervisor, SupervisorSection,
};
use ipc_schemas::{STATE_CONVERGED, STATE_DEGRADED, STATE_REFUSED};
use std::collections::BTreeMap;
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_dstcalib");
const SOURCE: &str = "synth:kitti-left,seed=3,frames=50";
const INIT: &str = "reference+perturb:1.5,0.02";
const SEED: u64 = 2;
const WINDOW: usize = 10;

fn stage(args: &[&str]) -> StageSection {
    StageSection {
        enabled: true,
        args: args.iter().map(|s| s.to_string()).collect(),
        cpus: Vec::new(),
        heartbeat_timeout_s: None,
    }
}

fn wire_state(s: WindowState) -> u32 {
    match s {
        WindowState::Converged | WindowState::Inconclusive => STATE_CONVERGED,
        WindowState::Degraded => STATE_DEGRADED,
        WindowState::Refused => STATE_REFUSED,
    }
}

fn apart(a: &Se3, b: &Se3) -> (f64, f64) {
    ((a.inverse() * *b).angle_deg(), (a.translation() - b.translation()).norm())
}

#[test]
fn threads_and_processes_publish_the_same_windows_in_lockstep() {
    // The threaded runtime.
    let source = dstcalib::sources::open_source(SOURCE, None).unwrap();
    let reference = source.frame(0).unwrap().reference.map(|r| r.camera_from_lidar);
    let init = parse_init(INIT, reference, SEED).unwrap();
    let frames: Vec<usize> = (0..source.len()).collect();
    let depth = DepthSource::simulated("simulated:good", SEED).unwrap();
    let cfg = PipelineConfig {
        window_frames: WINDOW,
        policy: Policy::Lossless,
        capacity: 2,
        streaming: true,
        lockstep: true,
    };
    let threads = run_threads(source.as_ref(), &frames, &init, depth, &CalibrateOptions::default(), &cfg, None, |_| {})
        .unwrap()
        .published;
    assert_eq!(threads.len(), frames.len() / WINDOW, "the threads solved {} windows", threads.len());

    // The processes, on the same stream from the same guess.
    let tmp = tempfile::tempdir().unwrap();
    let mut stages = BTreeMap::new();
    let window = WINDOW.to_string();
    let seed = SEED.to_string();
    stages.insert("average".to_string(), stage(&["--window", &window]));
    stages.insert("infer".to_string(), stage(&[]));
    stages.insert("refine".to_string(), stage(&[]));
    stages.insert("depth".to_string(), stage(&["--depth", "simulated:good", "--seed", &seed]));
    stages.insert("ingest".to_string(), stage(&["--rate-hz", "50", "--truth", "--lockstep", &window]));
    let deploy = Deploy {
        pipeline: PipelineSection {
            rig: "agree".into(),
            prefix: Some(format!("dstcalib_agree_{}_", std::process::id())),
            run_dir: tmp.path().to_path_buf(),
            source: Some(SOURCE.into()),
            camera: None,
            init: INIT.into(),
            seed: SEED,
            pathway: "pe".into(),
            sb_model: "shipped".into(),
        },
        supervisor: SupervisorSection { resume: false, ..Default::default() },
        stages,
    };
    let mut sup = Supervisor::start_with(deploy, BIN.into()).unwrap();
    assert_eq!(sup.init, init, "the two runtimes start from different guesses");
    let mut wire = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(900);
    while wire.len() < threads.len() && Instant::now() < deadline {
        assert!(sup.wait(Duration::from_millis(100)), "interrupted");
        for e in sup.poll().unwrap() {
            match e {
                Event::Estimate(x) => wire.push(*x),
                Event::Failed { stage, why } => panic!("{stage} failed: {why}"),
                _ => {}
            }
        }
    }
    sup.stop();
    wire.extend(sup.stopped_with.take());
    drop(sup);

    assert_eq!(
        wire.len(),
        threads.len(),
        "the processes published {} windows, the threads {}",
        wire.len(),
        threads.len()
    );
    for (p, e) in threads.iter().zip(&wire) {
        let (deg, m) = apart(&p.estimate, &extrinsic_se3(e));
        println!("window {}: {:?}, {deg:.2e}° / {m:.2e} m apart", p.window, p.state);
        assert_eq!(e.seq, p.window, "window numbers differ");
        assert_eq!(e.state, wire_state(p.state), "window {}: threads {:?}, processes {}", p.window, p.state, e.state);
        assert!(deg < 1e-6 && m < 1e-6, "window {}: the published extrinsics are {deg}° / {m} m apart", p.window);
    }
}
