//! The depth-model contract on the shared PyDNet: real tract inference, the d^C convention,
//! and refusals of a wrong input shape.

mod common;

use common::{data_dir, pydnet, pydnet_card};
use dstcalib::depth::{DepthModel, DepthModelError, ModelCard, ModelCardError, RelativeDepth, Resize};
use dstcalib::geometry::{project_zbuffer, ZBuffer};
use dstcalib::metrics::spearman;
use dstcalib::sources::open_source;

#[test]
fn pydnet_relative_depth_grows_with_distance() {
    let Some(d) = data_dir("pydnet_relative_depth_grows_with_distance") else { return };
    let card = ModelCard::read(&pydnet_card()).unwrap();
    let mut model = DepthModel::load(&pydnet(&d), card).unwrap();
    assert_eq!(model.input_shape(), &[1, 3, 192, 640]);
    let src = open_source(&format!("kitti-raw:{}", d.join("kitti_raw_2011_09_26").display()), None).unwrap();
    let frame = src.frame(0).unwrap();
    let mut rel = RelativeDepth::default();
    model.relative_depth(&frame.image, &mut rel).unwrap();
    assert_eq!((rel.width, rel.height), (1242, 375));
    assert!(rel.values.iter().all(|v| (0.0..=1.0).contains(v)));
    let mut zb = ZBuffer::new(1, 1);
    project_zbuffer(&frame.points, &frame.reference.unwrap().camera_from_lidar, &frame.camera, &mut zb);
    let (mut dc, mut z) = (Vec::new(), Vec::new());
    for (pix, depth, _) in zb.iter_filled() {
        dc.push(f64::from(rel.values[pix]));
        z.push(f64::from(depth));
    }
    // Models README: rank correlation 0.54-0.63 with inverse depth. d^C grows with depth,
    // so against depth it is positive; a sign error in the card would make it negative.
    let rho = spearman(&dc, &z);
    assert!((0.4..0.8).contains(&rho), "Spearman {rho}");
}

#[test]
fn wrong_input_shapes_are_refused_not_resized() {
    let Some(d) = data_dir("wrong_input_shapes_are_refused_not_resized") else { return };
    let card = ModelCard::read(&pydnet_card()).unwrap();
    let model = DepthModel::load(&pydnet(&d), card.clone()).unwrap();
    let e = model.run_tensor(&[1, 3, 192, 600], &vec![0.0; 3 * 192 * 600]).unwrap_err();
    assert!(matches!(e, DepthModelError::InputShape { .. }), "{e}");
    assert!(e.to_string().contains("[1, 3, 192, 600]") && e.to_string().contains("[1, 3, 192, 640]"));
    // With resize = "none" an image of another size is an error.
    let mut strict = card;
    strict.input.resize = Resize::None;
    let mut model = DepthModel::load(&pydnet(&d), strict).unwrap();
    let e = model.relative_depth(&image::RgbImage::new(1242, 375), &mut RelativeDepth::default()).unwrap_err();
    assert!(e.to_string().contains("1242x375") && e.to_string().contains("640x192"), "{e}");
    // A model without a card beside it says where it looked.
    let e = ModelCard::find_beside(&pydnet(&d)).unwrap_err();
    assert!(matches!(e, ModelCardError::NotFound { .. }) && e.to_string().contains("--model-card"), "{e}");
    // A missing ONNX file is named.
    let e = DepthModel::load(std::path::Path::new("/nonexistent/m.onnx"), ModelCard::read(&pydnet_card()).unwrap())
        .err()
        .unwrap();
    assert!(e.to_string().contains("/nonexistent/m.onnx"));
}
