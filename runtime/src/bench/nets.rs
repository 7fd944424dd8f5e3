//! The networks: PyDNet (the shared KITTI model), the Depth Anything V2 Small architecture and
//! the single-branch network's architecture (both generated with random weights by
//! tools/onnx_models.py), each timed on tract and, on the same file, input and thread count,
//! on onnxruntime (tools/ort_bench.py, once before and once after tract, the better session
//! kept); outputs compared. Plus one 512^3 MatMul, the kernels' own ratio. Then the depth
//! stage as it runs:
//! image resampled into the network, the network, percentiles, upsampling to the image.

use super::{median_p90, AllArgs};
use anyhow::{bail, Context};
use dstcalib::calibrate::SensorFrame;
use dstcalib::depth::{DepthModel, ModelCard, RelativeDepth};
use dstcalib::nn::{deterministic_input, Network};
use serde_json::{json, Map, Value};
use std::collections::hash_map::Entry;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

/// The card of the shared PyDNet, compiled in (the model itself is never copied).
const PYDNET_CARD: &str = include_str!("../../../tests/fixtures/pydnet_card.toml");
const WARMUP: usize = 3;

struct Net {
    key: &'static str,
    path: PathBuf,
    shape: Vec<usize>,
}

/// Writes the generated architecture models into `dir` unless they are there already.
/// Returns the Depth Anything V2 Small file, its card, the SB file and the plain MatMul.
pub fn generated_models(python: &str, tools: &Path, dir: &Path) -> anyhow::Result<GeneratedModels> {
    let dav2s = dir.join("dav2s_random_266x882.onnx");
    let card = dir.join("dav2s_random_266x882.card.toml");
    let sb = dir.join("sb_random_256x512.onnx");
    let matmul = dir.join("matmul_512.onnx");
    let script = tools.join("onnx_models.py");
    for (what, file) in [("dav2s", &dav2s), ("sb", &sb), ("matmul", &matmul)] {
        if file.is_file() && (what != "dav2s" || card.is_file()) {
            continue;
        }
        eprintln!("bench: generating {} with {} ...", file.display(), script.display());
        let st =
            Command::new(python).arg(&script).arg(what).arg("--out").arg(dir).status().with_context(|| {
                format!("running {python} {} (needs Python 3 with onnx and numpy)", script.display())
            })?;
        if !st.success() {
            bail!("{} {what} failed ({st}); pip install onnx numpy", script.display());
        }
    }
    Ok(GeneratedModels { dav2s, dav2s_card: card, sb, matmul })
}

/// The architecture files `tools/onnx_models.py` writes (random weights).
pub struct GeneratedModels {
    pub dav2s: PathBuf,
    pub dav2s_card: PathBuf,
    pub sb: PathBuf,
    /// One 1x512x512 by 512x512 MatMul: the kernels' own ratio, under every network's.
    pub matmul: PathBuf,
}

/// Median, p90 and fastest ms of `runs` runs, and the first output.
fn time_tract(net: &Net, runs: usize) -> anyhow::Result<(f64, f64, f64, Vec<f32>)> {
    let n: usize = net.shape.iter().product();
    let input = deterministic_input(n);
    let t0 = Instant::now();
    let network = Network::load(&net.path, &net.shape)?;
    eprintln!("bench: {} loaded and optimised in {:.1} s", net.path.display(), t0.elapsed().as_secs_f64());
    let mut first = Vec::new();
    for _ in 0..WARMUP {
        first = network.run(&net.shape, &input)?.swap_remove(0).values;
    }
    let mut ms = Vec::with_capacity(runs);
    for _ in 0..runs {
        let t = Instant::now();
        std::hint::black_box(network.run(&net.shape, &input)?);
        ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let (median, p90) = median_p90(&mut ms);
    // median_p90 sorted the runs.
    Ok((median, p90, ms.first().copied().unwrap_or(f64::NAN), first))
}

/// One network on onnxruntime: median ms, its first output, the onnxruntime version.
struct OrtRun {
    median_ms: f64,
    min_ms: Option<f64>,
    output: Vec<f32>,
    version: String,
}

impl OrtRun {
    /// The faster of two sessions on the same network: its median, and the fastest run of both.
    fn keep_better(&mut self, other: OrtRun) {
        let min_ms = match (self.min_ms, other.min_ms) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        };
        if other.median_ms < self.median_ms {
            *self = other;
        }
        self.min_ms = min_ms;
    }
}

/// onnxruntime on `paths`, keyed by path.
fn ort_peer(a: &AllArgs, paths: &[&Path]) -> anyhow::Result<std::collections::HashMap<String, OrtRun>> {
    let script = a.tools_dir()?.join("ort_bench.py");
    let out = Command::new(&a.python)
        .arg(&script)
        .args(["--threads", &a.threads.to_string(), "--runs", &a.runs.to_string()])
        .args(paths)
        .stderr(std::process::Stdio::inherit())
        .output()
        .with_context(|| format!("running {} {}", a.python, script.display()))?;
    if !out.status.success() {
        bail!("{} failed ({}); pip install onnxruntime numpy, or pass --no-ort", script.display(), out.status);
    }
    let v: Value = serde_json::from_slice(&out.stdout).context("reading ort_bench.py's JSON")?;
    let mut m = std::collections::HashMap::new();
    for p in paths {
        let key = p.display().to_string();
        let e = &v[&key];
        let median = e["median_ms"].as_f64().context("ort_bench.py: no median_ms")?;
        let output: Vec<f32> = e["output"]
            .as_array()
            .map(|a| a.iter().filter_map(Value::as_f64).map(|x| x as f32).collect())
            .unwrap_or_default();
        let min_ms = e["min_ms"].as_f64();
        m.insert(
            key,
            OrtRun { median_ms: median, min_ms, output, version: e["version"].as_str().unwrap_or("?").to_string() },
        );
    }
    Ok(m)
}

/// Largest |a - b| over the largest |b| (0 when b is all zeros and a equals it).
fn relative_diff(a: &[f32], b: &[f32]) -> Option<f64> {
    if a.len() != b.len() || a.is_empty() {
        return None;
    }
    let scale = b.iter().fold(0.0f64, |m, v| m.max(f64::from(v.abs())));
    let diff = a.iter().zip(b).fold(0.0f64, |m, (x, y)| m.max(f64::from((x - y).abs())));
    Some(if scale > 0.0 { diff / scale } else { diff })
}

pub(super) fn run(a: &AllArgs, notes: &mut Vec<String>) -> anyhow::Result<Map<String, Value>> {
    let mut out = Map::new();
    let dir = a.models_dir.clone().unwrap_or_else(|| std::env::temp_dir().join("dstcalib-bench-models"));
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let GeneratedModels { dav2s, dav2s_card, sb, matmul } = generated_models(&a.python, &a.tools_dir()?, &dir)?;
    let mut nets = vec![Net { key: "matmul_512", path: matmul, shape: vec![1, 512, 512] }];
    notes.push(
        "matmul_512 is one 1x512x512 by 512x512 MatMul (134 M multiply-adds, tools/onnx_models.py): no \
         convolution or packing of ours, so its tract/onnxruntime ratio is the matrix kernels' own, the floor \
         under every network's"
            .into(),
    );
    if a.pydnet.is_file() {
        nets.push(Net { key: "depth_pydnet", path: a.pydnet.clone(), shape: vec![1, 3, 192, 640] });
    } else {
        notes.push(format!("PyDNet not found at {} (pass --pydnet): its figures are null", a.pydnet.display()));
    }
    nets.push(Net { key: "depth_dav2s", path: dav2s.clone(), shape: vec![1, 3, 266, 882] });
    match &a.sb_model {
        Some(m) => {
            let module = dstcalib::sb::EvalModule::load(m)?;
            let vc = module.virtual_camera;
            nets.push(Net { key: "sb", path: m.clone(), shape: vec![1, 3, vc.height as usize, vc.width as usize] });
            notes.push(format!("sb is the trained evaluation module {}; depth_dav2s the architecture with random weights (tools/onnx_models.py)", m.display()));
        }
        None => {
            // The shipped module, written out so onnxruntime reads the same bytes.
            let shipped = dir.join("sb_kitti_double.onnx");
            std::fs::write(&shipped, dstcalib::shipped::SB_ONNX)
                .with_context(|| format!("writing {}", shipped.display()))?;
            nets.push(Net { key: "sb", path: shipped, shape: vec![1, 3, 256, 512] });
            nets.push(Net { key: "sb_arch", path: sb.clone(), shape: vec![1, 3, 256, 512] });
            notes.push(
                "sb is the shipped evaluation module (models/sb_kitti_double.onnx; --sb-model times another); sb_arch the \
                 paper-sized architecture sketch and depth_dav2s Depth Anything V2-S, both with random weights \
                 (tools/onnx_models.py)"
                    .into(),
            );
        }
    }
    // The embedded default's depth network, written out so onnxruntime reads the same bytes.
    let shipped_depth = dir.join("depth_synth.onnx");
    std::fs::write(&shipped_depth, dstcalib::shipped::DEPTH_ONNX)
        .with_context(|| format!("writing {}", shipped_depth.display()))?;
    nets.push(Net { key: "depth_default", path: shipped_depth, shape: vec![1, 3, 96, 320] });
    notes.push("depth_default is the shipped synthetic-world depth network (models/depth_synth.onnx, 320x96); depth_default_stage_ms the depth stage with it on a 1242x375 frame".into());
    // onnxruntime runs before and after tract, and each network keeps its better session: on a
    // shared machine whose speed drifts by tens of per cent over minutes, one session minutes
    // away from tract's runs made the ratio a measure of the drift (a 512^3 MatMul came out at
    // 0.97x and 2.34x in two runs of the same binaries).
    let paths: Vec<&Path> = nets.iter().map(|n| n.path.as_path()).collect();
    let before = if a.no_ort { None } else { Some(ort_peer(a, &paths)?) };
    let mut timed = Vec::new();
    for net in &nets {
        eprintln!("bench: tract on {} ({} runs) ...", net.path.display(), a.runs);
        timed.push(time_tract(net, a.runs)?);
    }
    let peer = match before {
        Some(mut before) => {
            for (key, after) in ort_peer(a, &paths)? {
                match before.entry(key) {
                    Entry::Occupied(mut b) => b.get_mut().keep_better(after),
                    Entry::Vacant(slot) => drop(slot.insert(after)),
                }
            }
            Some(before)
        }
        None => None,
    };
    for (net, (median, p90, fastest, output)) in nets.iter().zip(timed) {
        out.insert(format!("{}_ms", net.key), json!(median));
        out.insert(format!("{}_p90_ms", net.key), json!(p90));
        out.insert(format!("{}_min_ms", net.key), json!(fastest));
        if let Some(o) = peer.as_ref().and_then(|p| p.get(&net.path.display().to_string())) {
            out.insert(format!("{}_ort_ms", net.key), json!(o.median_ms));
            out.insert(format!("{}_tract_over_ort", net.key), json!(median / o.median_ms));
            // The fastest runs' ratio: on a shared machine interference only adds time, and the
            // two sides run minutes apart, so this is the steadier comparison of the two.
            out.insert(format!("{}_ort_min_ms", net.key), json!(o.min_ms));
            out.insert(format!("{}_tract_over_ort_fastest", net.key), json!(o.min_ms.map(|m| fastest / m)));
            out.insert(format!("{}_output_rel_diff", net.key), json!(relative_diff(&output, &o.output)));
            out.insert("onnxruntime_version".into(), json!(o.version));
        } else {
            out.insert(format!("{}_ort_ms", net.key), Value::Null);
        }
    }

    // The depth stage as the pipeline runs it, on a synthetic KITTI-sized image.
    let source = dstcalib::sources::open_source("synth:kitti-left,frames=1", None)?;
    let frame = SensorFrame::load(source.as_ref(), 0)?;
    let mut stage_models = Vec::new();
    if a.pydnet.is_file() {
        stage_models.push((
            "depth_pydnet_stage_ms",
            a.pydnet.clone(),
            ModelCard::parse(Path::new("pydnet_card.toml"), PYDNET_CARD)?,
        ));
    }
    stage_models.push(("depth_dav2s_stage_ms", dav2s, ModelCard::read(&dav2s_card)?));
    for (key, path, card) in stage_models {
        let mut model = DepthModel::load(&path, card)?;
        let mut rel = RelativeDepth::default();
        for _ in 0..WARMUP.min(2) {
            model.relative_depth(&frame.image, &mut rel)?;
        }
        let runs = a.runs.clamp(1, 10);
        let mut ms = Vec::new();
        for _ in 0..runs {
            let t = Instant::now();
            model.relative_depth(&frame.image, &mut rel)?;
            ms.push(t.elapsed().as_secs_f64() * 1e3);
        }
        out.insert(key.into(), json!(median_p90(&mut ms).0));
    }
    Ok(out)
}
