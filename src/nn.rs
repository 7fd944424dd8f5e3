//! Any ONNX network on tract with one fixed input shape: the plan is typed, optimised and made
//! runnable once at load (the single-branch evaluation module and the benchmarks use it; the
//! depth networks have [`crate::depth::DepthModel`], which adds their pre/post-processing).

use std::path::{Path, PathBuf};
use tract_onnx::prelude::*;

/// Why a network could not be loaded or run.
#[derive(Debug, thiserror::Error)]
pub enum NetworkError {
    #[error("loading {}: {detail}", path.display())]
    Load { path: PathBuf, detail: String },
    #[error("input has shape {found:?} ({len} values); the network was loaded for {expected:?}")]
    InputShape { found: Vec<usize>, len: usize, expected: Vec<usize> },
    #[error("running the network: {0}")]
    Run(String),
}

/// One output of a run: its shape and values (f32, row-major).
#[derive(Debug, Clone, PartialEq)]
pub struct Output {
    pub shape: Vec<usize>,
    pub values: Vec<f32>,
}

pub struct Network {
    pub path: PathBuf,
    input_shape: Vec<usize>,
    plan: std::sync::Arc<TypedRunnableModel>,
    /// The plan's run state, kept from run to run (a fresh one per run costs a state for every
    /// node; the lock is uncontended: each stage runs its own network). tract clears its
    /// values after every successful run; after a failed one it is replaced by a new state.
    /// It also keeps tract's packed operands and scratch (up to tract's
    /// `TRACT_KEPT_PACK_BYTES`, 64 MiB) on the thread that runs it.
    state: std::sync::Mutex<TypedSimpleState>,
}

impl Network {
    /// Loads `path` with its first input fixed to `input_shape` (f32) and optimises the plan.
    pub fn load(path: &Path, input_shape: &[usize]) -> Result<Self, NetworkError> {
        let err = |e: TractError| NetworkError::Load { path: path.to_path_buf(), detail: format!("{e:#}") };
        if !path.is_file() {
            return Err(NetworkError::Load { path: path.to_path_buf(), detail: "no such file".into() });
        }
        Self::plan(path, tract_onnx::onnx().model_for_path(path).map_err(err)?, input_shape)
    }

    /// [`Network::load`] of ONNX bytes (a model shipped inside the binary); `label` names it in
    /// messages.
    pub fn load_bytes(label: &Path, bytes: &[u8], input_shape: &[usize]) -> Result<Self, NetworkError> {
        let model = tract_onnx::onnx()
            .model_for_read(&mut std::io::Cursor::new(bytes))
            .map_err(|e| NetworkError::Load { path: label.to_path_buf(), detail: format!("{e:#}") })?;
        Self::plan(label, model, input_shape)
    }

    fn plan(path: &Path, model: InferenceModel, input_shape: &[usize]) -> Result<Self, NetworkError> {
        let err = |e: TractError| NetworkError::Load { path: path.to_path_buf(), detail: format!("{e:#}") };
        let plan = model
            .with_input_fact(0, f32::fact(input_shape).into())
            .map_err(err)?
            .into_optimized()
            .map_err(err)?
            .into_runnable()
            .map_err(err)?;
        let state = std::sync::Mutex::new(TypedSimpleState::new(&plan).map_err(err)?);
        Ok(Self { path: path.to_path_buf(), input_shape: input_shape.to_vec(), plan, state })
    }

    pub fn input_shape(&self) -> &[usize] {
        &self.input_shape
    }

    /// Runs the network on `data` of `shape`; another shape is refused, never reshaped.
    pub fn run(&self, shape: &[usize], data: &[f32]) -> Result<Vec<Output>, NetworkError> {
        if shape != self.input_shape.as_slice() || data.len() != shape.iter().product::<usize>() {
            return Err(NetworkError::InputShape {
                found: shape.to_vec(),
                len: data.len(),
                expected: self.input_shape.clone(),
            });
        }
        let t = Tensor::from_shape(shape, data).map_err(|e| NetworkError::Run(format!("{e:#}")))?;
        let fresh = || TypedSimpleState::new(&self.plan).map_err(|e| NetworkError::Run(format!("{e:#}")));
        let mut state = match self.state.lock() {
            Ok(s) => s,
            // A run that panicked inside tract: its state is not to be trusted.
            Err(poisoned) => {
                self.state.clear_poison();
                let mut s = poisoned.into_inner();
                *s = fresh()?;
                s
            }
        };
        let out = state.run(tvec!(t.into()));
        if out.is_err() {
            // tract clears a run's values only when it succeeds: start the next one afresh.
            *state = fresh()?;
        }
        drop(state);
        clear_upper_vector_state();
        let out = out.map_err(|e| NetworkError::Run(format!("{e:#}")))?;
        out.iter()
            .map(|o| {
                let view = o.to_plain_array_view::<f32>().map_err(|e| NetworkError::Run(format!("{e:#}")))?;
                // Row-major outputs (all of them, in practice) are one copy, not an iterator.
                let values = view.as_slice().map_or_else(|| view.iter().copied().collect(), <[f32]>::to_vec);
                Ok(Output { shape: o.shape().to_vec(), values })
            })
            .collect()
    }
}

/// The metadata (`metadata_props`) of an ONNX file, as (key, value) pairs in file order.
pub fn onnx_metadata(path: &Path) -> Result<Vec<(String, String)>, NetworkError> {
    let proto = tract_onnx::onnx()
        .proto_model_for_path(path)
        .map_err(|e| NetworkError::Load { path: path.to_path_buf(), detail: format!("{e:#}") })?;
    Ok(proto.metadata_props.iter().map(|e| (e.key.clone(), e.value.clone())).collect())
}

/// [`onnx_metadata`] of ONNX bytes.
pub fn onnx_metadata_bytes(label: &Path, bytes: &[u8]) -> Result<Vec<(String, String)>, NetworkError> {
    let proto = tract_onnx::onnx()
        .proto_model_for_read(&mut std::io::Cursor::new(bytes))
        .map_err(|e| NetworkError::Load { path: label.to_path_buf(), detail: format!("{e:#}") })?;
    Ok(proto.metadata_props.iter().map(|e| (e.key.clone(), e.value.clone())).collect())
}

/// The instruction-set choice [`tune_tract_for_cpu`] made for this process (the value of
/// `TRACT_CPU_ISA`), or None when tract uses everything it detects.
pub fn tract_cpu_isa() -> Option<String> {
    std::env::var("TRACT_CPU_ISA").ok()
}

/// On AMD Zen 3/4 (CPU family 0x19) tract's AVX-512 kernels are slower than its AVX2+FMA ones:
/// Zen 4 executes 512-bit FMAs as two 256-bit halves, and tract's 16x12 AVX-512 tile packs more
/// for the same work. Measured there (EPYC family 25 model 17, one thread): the SB architecture
/// 50.4 -> 37.4 ms, PyDNet 183 -> 147 ms, Depth Anything V2-S 2020 -> 1792 ms with
/// `TRACT_CPU_ISA=-avx512f`. This sets that unless the user set `TRACT_CPU_ISA` (an empty value
/// keeps every kernel).
///
/// Elsewhere tract keeps every kernel it detects. On the Intel Xeon @ 2.60 GHz (Sapphire Rapids,
/// family 6), one of the machines this project runs on, AVX-512 is as fast or faster. The figures
/// are the fastest of N runs in `examples/net_profile`, six interleaved rounds (means drift by
/// 30 % on this shared machine, enough to suggest switching it off everywhere):
/// - the shipped SB module 4.47 ms with AVX-512, 4.85 ms without;
/// - PyDNet 150.5 / 151.9 ms;
/// - the shipped depth network 9.20 / 8.94 ms;
/// - Depth Anything V2-S 1919 / 2053 ms;
/// - one 512^3 MatMul 2.31 / 3.21 ms.
///
/// Call at the start of `main`, before any thread exists and before tract runs (it reads the
/// knob once).
pub fn tune_tract_for_cpu() {
    if std::env::var_os("TRACT_CPU_ISA").is_some() {
        return;
    }
    #[cfg(target_arch = "x86_64")]
    {
        let (vendor, family) = {
            let v = std::arch::x86_64::__cpuid(0);
            let f = std::arch::x86_64::__cpuid(1).eax;
            let base = (f >> 8) & 0xf;
            let family = if base == 0xf { base + ((f >> 20) & 0xff) } else { base };
            ([v.ebx, v.edx, v.ecx], family)
        };
        let amd = vendor == [0x6874_7541, 0x6974_6e65, 0x444d_4163]; // "AuthenticAMD"
        if amd && family == 0x19 {
            // Edition 2021: set_var is safe; this runs before any other thread (see above).
            std::env::set_var("TRACT_CPU_ISA", "-avx512f");
        }
    }
}

/// Matrix products of every tract plan in this process on `threads` threads (1: on the calling
/// thread, tract's default). Call once, before loading.
pub fn set_threads(threads: usize) {
    use tract_linalg::multithread::{set_default_executor, Executor};
    set_default_executor(if threads <= 1 { Executor::SingleThread } else { Executor::multithread(threads) });
}

/// The input every benchmark and peer feeds (tools/ort_bench.py computes the same):
/// `x[i] = ((i * 7919) % 1000) / 1000 - 0.5`.
pub fn deterministic_input(len: usize) -> Vec<f32> {
    (0..len).map(|i| ((i as u64 * 7919) % 1000) as f32 / 1000.0 - 0.5).collect()
}

/// tract's AVX/AVX-512 kernels return with the upper halves of the vector registers dirty.
/// On this machine (AMD EPYC, AVX-512) every SSE instruction on the same thread then runs
/// ~4x slower until a `vzeroupper`: measured with `examples/dar_timing --with-model`, the
/// map application went from 1.3 ms to 5.3 ms per KITTI frame and the least-squares fit
/// from 0.04 to 0.14 ms. Clearing the state after each inference restores the speed.
#[allow(unsafe_code)]
pub fn clear_upper_vector_state() {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx") {
            #[target_feature(enable = "avx")]
            unsafe fn zeroupper() {
                std::arch::x86_64::_mm256_zeroupper();
            }
            // SAFETY: AVX is present (checked above). vzeroupper only zeroes the upper halves
            // of the vector registers, which the ABI treats as clobbered across this call.
            unsafe { zeroupper() }
        }
    }
}
