//! The window pose estimator alone on the synthetic stream, from seeded perturbations, with
//! the camera depth cloud built the way `calibrate` builds it (robust DAR at the initial
//! guess): point-to-point against point-to-plane proposals, e_r / e_t / iterations / time per
//! trial. `cargo run --release --example pe_probe -- [FRAMES] [TRIALS] [DEG] [M] [SEED]`
//! (defaults 10 6 5 0.5 0; each perturbation is two draws composed, 2*[±DEG, ±M]).

use dstcalib::calibrate::{front_stages, CalibrateOptions, SensorFrame};
use dstcalib::dar::DarConfig;
use dstcalib::depth::DepthSource;
use dstcalib::geometry::{sample_perturbation, PerturbRange, Se3};
use dstcalib::metrics::extrinsic_error;
use dstcalib::pose::{estimate, PeConfig, PeFrame};
use dstcalib::stages::{DepthStage, InferStage, RefineStage};
use rand::SeedableRng;
use std::time::Instant;

fn main() -> anyhow::Result<()> {
    // As every dstcalib process does (the allocator keeps freed memory; tract's kernels).
    dstcalib::tune_process();
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
        .with_writer(std::io::stderr)
        .init();
    let args: Vec<String> = std::env::args().skip(1).collect();
    let arg = |k: usize, d: f64| args.get(k).and_then(|s| s.parse().ok()).unwrap_or(d);
    let (n, trials, deg, m, seed) =
        (arg(0, 10.0) as usize, arg(1, 6.0) as usize, arg(2, 5.0), arg(3, 0.5), arg(4, 0.0));
    let source = dstcalib::sources::open_source(&format!("synth:kitti-left,frames={n}"), None)?;
    let frames: Vec<SensorFrame> = (0..n).map(|i| SensorFrame::load(source.as_ref(), i)).collect::<Result<_, _>>()?;
    let reference = frames[0].reference.expect("synthetic frames have a reference");
    let opts = CalibrateOptions::default();
    let variants: Vec<(&str, PeConfig)> = vec![
        ("p2p", opts.pe),
        ("p2p extrap", PeConfig { extrapolate: true, ..opts.pe }),
        ("p2plane extrap", PeConfig { point_to_plane: true, extrapolate: true, ..opts.pe }),
        ("p2plane x ltol 1e-4", PeConfig { point_to_plane: true, extrapolate: true, loss_tolerance: 1e-4, ..opts.pe }),
        ("p2plane x ltol 1e-3", PeConfig { point_to_plane: true, extrapolate: true, loss_tolerance: 1e-3, ..opts.pe }),
    ];
    let mut sums = vec![(0.0, 0.0, 0.0, 0.0); variants.len()];
    for k in 0..trials {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed as u64 + k as u64);
        let range = PerturbRange::new(deg, m);
        let a = sample_perturbation(&mut rng, range).to_se3();
        let init: Se3 = sample_perturbation(&mut rng, range).to_se3() * a * reference;
        let mut depth = DepthStage::new(DepthSource::simulated("simulated:good", 0)?);
        let mut refine = RefineStage::new(DarConfig::default());
        let mut infer = InferStage::new(opts.infer_config());
        // PE_Q_AT=truth: DAR at the reference instead of the initial guess (separates DAR's
        // bias at a wrong guess from the estimator's).
        let dar_at = if std::env::var("PE_Q_AT").is_ok_and(|v| v == "truth") { reference } else { init };
        let t = Instant::now();
        let pe: Vec<PeFrame> = frames
            .iter()
            .filter_map(|f| {
                let c = front_stages(f, &dar_at, &mut depth, &mut refine, &mut infer).ok()?;
                PeFrame::new(&f.points, c.cloud.as_deref().ok()?, f.camera, opts.lidar_stride)
            })
            .collect();
        let prep = t.elapsed().as_secs_f64();
        let e0 = extrinsic_error(&init, &reference);
        for (name, cfg) in &variants {
            let r = estimate(&pe, &reference, &PeConfig { max_iterations: 0, ..*cfg });
            println!("  {name:18} loss at the reference {:.4}", r.loss_initial);
        }
        println!(
            "trial {k}: init {:.3}° / {:.3} m, {} frames (front stages {:.2} s)",
            e0.e_r_deg,
            e0.e_t_m,
            pe.len(),
            prep
        );
        for (v, (name, cfg)) in variants.iter().enumerate() {
            let t = Instant::now();
            let r = estimate(&pe, &init, cfg);
            let s = t.elapsed().as_secs_f64();
            let e = extrinsic_error(&r.camera_from_lidar, &reference);
            println!(
                "  {name:18} {:.3}° / {:.3} m (x {:+.3} y {:+.3} z {:+.3})  it {:3} ({:3} passes)  loss {:.4} -> {:.4}  {:.2} s",
                e.e_r_deg, e.e_t_m, e.x_m, e.y_m, e.z_m, r.iterations, r.passes, r.loss_initial, r.loss_final, s
            );
            sums[v].0 += e.e_r_deg;
            sums[v].1 += e.e_t_m;
            sums[v].2 += s;
            sums[v].3 += r.iterations as f64;
        }
    }
    let t = trials.max(1) as f64;
    println!("mean over {trials} trials:");
    for ((name, _), s) in variants.iter().zip(&sums) {
        println!("  {name:18} {:.3}° / {:.3} m  it {:.1}  {:.2} s", s.0 / t, s.1 / t, s.3 / t, s.2 / t);
    }
    Ok(())
}
