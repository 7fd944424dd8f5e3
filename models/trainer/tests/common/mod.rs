//! What the trainer's integration tests share.
#![allow(dead_code)]

use candle_core::{Device, Tensor};
use dstcalib::geometry::PinholeCamera;
use dstcalib_trainer::model::{SbConfig, SbNet};
use dstcalib_trainer::train::{CheckpointState, TrainConfig};

/// A checkpoint state for exports outside a training run.
pub fn state() -> CheckpointState {
    CheckpointState {
        config: TrainConfig::default(),
        step: 0,
        datasets: vec![],
        virtual_camera: PinholeCamera::virtual_camera(),
        history: vec![],
        seconds: 0.0,
        validation: None,
    }
}

/// Every weight random, batch normalisation's statistics too (the residual branches start at zero in training, which would hide a
/// wrong export of them), biases N(0, bias_std²), outputs multiplied by `output_scale` so they
/// are O(1).
pub fn random_net(seed: u64, output_scale: f32, bias_std: f32) -> SbNet {
    // With batch normalisation: its fold into the convolutions is part of what is compared.
    let config = SbConfig {
        rotation_scale: output_scale,
        translation_scale: output_scale,
        batch_norm: true,
        ..Default::default()
    };
    let (vm, net) = SbNet::init(config, seed).unwrap();
    for (name, var) in vm.data().lock().unwrap().iter() {
        let dims = var.dims().to_vec();
        let fan_in: usize = dims[1..].iter().product::<usize>().max(1);
        // Batch normalisation's statistics and affine parameters: around what training
        // leaves (a variance is positive), far enough from (0, 1) that a wrong fold shows.
        let value = if name.ends_with("running_var") {
            (Tensor::randn(0f32, 1.0, dims.as_slice(), &Device::Cpu).unwrap().abs().unwrap() + 0.3).unwrap()
        } else if name.ends_with("gamma") {
            (Tensor::randn(0f32, 0.3, dims.as_slice(), &Device::Cpu).unwrap() + 1.0).unwrap()
        } else if name.ends_with("running_mean") || name.ends_with("beta") {
            Tensor::randn(0f32, 0.3, dims.as_slice(), &Device::Cpu).unwrap()
        } else {
            let std = if name.ends_with("bias") { bias_std } else { (1.5 / fan_in as f32).sqrt() };
            Tensor::randn(0f32, std, dims.as_slice(), &Device::Cpu).unwrap()
        };
        var.set(&value).unwrap();
    }
    net
}
