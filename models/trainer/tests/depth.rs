//! The synthetic-world depth network: its export against candle on tract, through dstcalib's
//! depth stage with the card the export writes, and a few training steps.

use candle_core::{Device, Tensor};
use dstcalib::calibrate::SensorFrame;
use dstcalib::depth::{DepthModel, ModelCard, RelativeDepth};
use dstcalib::sources::open_source;
use dstcalib_trainer::depthnet::{
    export_depth, load_depth, load_samples, ssi_loss, train_depth, DepthNet, DepthNetConfig,
};

/// tract (through `DepthModel`, the card read back from beside the file) equals candle within
/// 1e-4 on the same input (catches the Resize coordinate mode or a skip concatenated in the
/// wrong order), and the depth stage turns a synthetic image into relative depth at the
/// image's size.
#[test]
fn the_depth_export_runs_in_the_depth_stage_as_trained() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("ck");
    let sources = vec!["synth:kitti-left,seed=2,frames=2".to_string()];
    let config = DepthNetConfig::default();
    let samples = load_samples(&sources, 2, &config, || {}).unwrap();
    let (state, _) = train_depth(&samples, &sources, 2, config, 2, 2, 1e-3, 0, &data, |_, _| {}).unwrap();
    let (state2, net) = load_depth(&data).unwrap();
    assert_eq!(state2.step, state.step);
    let onnx = dir.path().join("depth.onnx");
    export_depth(&net, &state2, &onnx).unwrap();
    let (card, _) = ModelCard::find_beside(&onnx).unwrap();
    let mut model = DepthModel::load(&onnx, card).unwrap();
    let x = &samples[0].input;
    let want: Vec<f32> = net
        .forward(&Tensor::from_slice(x, (1, 3, 96, 320), &Device::Cpu).unwrap())
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let (shape, got) = model.run_tensor(&[1, 3, 96, 320], x).unwrap();
    assert_eq!(shape, vec![1, 1, 96, 320]);
    let scale = want.iter().map(|v| v.abs()).fold(0.0, f32::max).max(1e-3);
    let diff = want.iter().zip(&got).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
    assert!(diff <= 1e-4 * scale.max(1.0), "max |candle - tract| = {diff} (outputs up to {scale})");
    let source = open_source(&sources[0], None).unwrap();
    let f = SensorFrame::load(source.as_ref(), 0).unwrap();
    let mut rel = RelativeDepth::default();
    model.relative_depth(&f.image, &mut rel).unwrap();
    assert_eq!((rel.width, rel.height), (f.image.width(), f.image.height()));
    assert!(rel.values.iter().all(|v| (0.0..=1.0).contains(v)));
}

/// The loss is invariant to the prediction's scale and shift and zero for a perfect one (catches
/// the closed-form alignment solved for the target instead of the prediction).
#[test]
fn ssi_loss_ignores_scale_and_shift() {
    let g: Vec<f32> = (0..50).map(|i| 0.2 + (i as f32 * 0.37).sin().abs()).collect();
    let p: Vec<f32> = g.iter().map(|v| 3.0 * v - 0.7).collect();
    let t = |v: &[f32]| Tensor::from_slice(v, (1, v.len()), &Device::Cpu).unwrap();
    let l: f32 = ssi_loss(&t(&p), &t(&g)).unwrap().to_scalar().unwrap();
    assert!(l < 1e-4, "{l}");
    let q: Vec<f32> = g.iter().rev().copied().collect();
    assert!(ssi_loss(&t(&q), &t(&g)).unwrap().to_scalar::<f32>().unwrap() > 0.05);
}

/// The card's sign follows the scale the loss aligned the output with: a network that learned
/// disparity upside down (the loss cannot tell) gets `sign = -1` (bug caught: the first
/// trained model shipped with +1 and DAR's AbsRel was 3.3 instead of 0.11).
#[test]
fn the_alignment_scale_keeps_its_sign() {
    use dstcalib_trainer::depthnet::ssi_alignment;
    let g: Vec<f32> = (0..50).map(|i| 0.2 + (i as f32 * 0.37).sin().abs()).collect();
    let t = |v: &[f32]| Tensor::from_slice(v, (1, v.len()), &Device::Cpu).unwrap();
    for (scale, want) in [(2.5f32, 1.0f32), (-0.8, -1.0)] {
        let p: Vec<f32> = g.iter().map(|v| scale * v + 4.0).collect();
        let (s, _) = ssi_alignment(&t(&p), &t(&g)).unwrap();
        let s: f32 = s.flatten_all().unwrap().to_vec1::<f32>().unwrap()[0];
        assert!((s - 1.0 / scale).abs() < 1e-3 && s.signum() == want, "{scale}: {s}");
    }
}

/// 60 steps on 3 frames lower the loss (catches gradients not reaching the decoder).
#[test]
fn a_few_depth_steps_lower_the_loss() {
    let dir = tempfile::tempdir().unwrap();
    let sources = vec!["synth:kitti-left,seed=3,frames=3".to_string()];
    let config = DepthNetConfig::default();
    let samples = load_samples(&sources, 3, &config, || {}).unwrap();
    let (state, _net): (_, DepthNet) =
        train_depth(&samples, &sources, 3, config, 60, 2, 3e-3, 1, dir.path(), |_, _| {}).unwrap();
    let first = state.history.first().unwrap().1;
    let last = state.history.last().unwrap().1;
    assert!(last < 0.8 * first, "loss {first} -> {last}: {:?}", state.history);
}
