//! ONNX export written by the project: the graph is built from the ONNX protobuf types that
//! tract-onnx exposes (`tract_onnx::pb`) and encoded with prost. Opset 17.

use anyhow::{Context, Result};
use candle_core::Tensor;
use prost::Message;
use tract_onnx::pb;

pub const OPSET: i64 = 17;
/// ONNX IR version 8 (opset 17's).
pub const IR_VERSION: i64 = 8;

/// Nodes, initialisers and unique names of a graph under construction.
pub struct OnnxBuilder {
    nodes: Vec<pb::NodeProto>,
    inits: Vec<pb::TensorProto>,
    outputs: Vec<(String, Vec<i64>)>,
    n: usize,
    batch: i64,
}

fn attr_int(name: &str, v: i64) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.into(),
        r#type: pb::attribute_proto::AttributeType::Int as i32,
        i: v,
        ..Default::default()
    }
}

fn attr_ints(name: &str, v: &[i64]) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.into(),
        r#type: pb::attribute_proto::AttributeType::Ints as i32,
        ints: v.to_vec(),
        ..Default::default()
    }
}

fn attr_string(name: &str, v: &str) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.into(),
        r#type: pb::attribute_proto::AttributeType::String as i32,
        s: v.as_bytes().to_vec(),
        ..Default::default()
    }
}

fn value_info(name: &str, shape: &[i64]) -> pb::ValueInfoProto {
    use pb::tensor_shape_proto::{dimension::Value, Dimension};
    pb::ValueInfoProto {
        name: name.into(),
        r#type: Some(pb::TypeProto {
            value: Some(pb::type_proto::Value::TensorType(pb::type_proto::Tensor {
                elem_type: pb::tensor_proto::DataType::Float as i32,
                shape: Some(pb::TensorShapeProto {
                    dim: shape
                        .iter()
                        .map(|d| Dimension { value: Some(Value::DimValue(*d)), ..Default::default() })
                        .collect(),
                }),
            })),
            ..Default::default()
        }),
        ..Default::default()
    }
}

impl OnnxBuilder {
    /// A graph for inputs of batch size `batch`.
    pub fn new(batch: usize) -> Self {
        Self { nodes: Vec::new(), inits: Vec::new(), outputs: Vec::new(), n: 0, batch: batch as i64 }
    }

    fn name(&mut self, base: &str) -> String {
        self.n += 1;
        format!("{base}_{}", self.n)
    }

    fn node(&mut self, op: &str, inputs: &[&str], attrs: Vec<pb::AttributeProto>) -> String {
        let out = self.name(&op.to_lowercase());
        self.node_to(op, inputs, attrs, &out);
        out
    }

    fn node_to(&mut self, op: &str, inputs: &[&str], attrs: Vec<pb::AttributeProto>, out: &str) {
        self.nodes.push(pb::NodeProto {
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: vec![out.to_string()],
            name: format!("{op}_{}", self.nodes.len()),
            op_type: op.into(),
            attribute: attrs,
            ..Default::default()
        });
    }

    /// A float initialiser from a candle tensor (its values and shape).
    pub fn init(&mut self, name: &str, t: &Tensor) -> Result<String> {
        let values: Vec<f32> = t.flatten_all()?.to_vec1()?;
        let dims = t.dims().iter().map(|d| *d as i64).collect();
        self.init_values(name, dims, values)
    }

    fn init_values(&mut self, name: &str, dims: Vec<i64>, values: Vec<f32>) -> Result<String> {
        // A layer used twice (CBAM's shared MLP) names its weights once: ONNX wants unique
        // initialisers (onnxruntime warned of duplicates and stopped folding them).
        if self.inits.iter().any(|t| t.name == name) {
            return Ok(name.into());
        }
        let raw: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.inits.push(pb::TensorProto {
            dims,
            data_type: pb::tensor_proto::DataType::Float as i32,
            name: name.into(),
            raw_data: raw,
            ..Default::default()
        });
        Ok(name.into())
    }

    pub fn conv(
        &mut self,
        x: &str,
        name: &str,
        w: &Tensor,
        b: &Tensor,
        stride: (usize, usize),
        pad: usize,
    ) -> Result<String> {
        let dims = w.dims4().context("conv weight")?;
        let wn = self.init(&format!("{name}.weight"), w)?;
        let bn = self.init(&format!("{name}.bias"), b)?;
        let p = pad as i64;
        let attrs = vec![
            attr_ints("kernel_shape", &[dims.2 as i64, dims.3 as i64]),
            attr_ints("strides", &[stride.0 as i64, stride.1 as i64]),
            attr_ints("pads", &[p, p, p, p]),
            attr_ints("dilations", &[1, 1]),
            attr_int("group", 1),
        ];
        Ok(self.node("Conv", &[x, &wn, &bn], attrs))
    }

    /// y = x W^T + b.
    pub fn gemm(&mut self, x: &str, name: &str, w: &Tensor, b: &Tensor) -> Result<String> {
        let wn = self.init(&format!("{name}.weight"), w)?;
        let bn = self.init(&format!("{name}.bias"), b)?;
        Ok(self.node("Gemm", &[x, &wn, &bn], vec![attr_int("transB", 1)]))
    }

    pub fn unary(&mut self, op: &str, x: &str) -> Result<String> {
        Ok(self.node(op, &[x], vec![]))
    }

    pub fn binary(&mut self, op: &str, a: &str, b: &str) -> Result<String> {
        Ok(self.node(op, &[a, b], vec![]))
    }

    /// A reduction over one axis, keeping it (opset 17: axes as an attribute).
    pub fn reduce(&mut self, op: &str, x: &str, axis: i64) -> Result<String> {
        Ok(self.node(op, &[x], vec![attr_ints("axes", &[axis]), attr_int("keepdims", 1)]))
    }

    pub fn concat(&mut self, xs: &[&str], axis: i64) -> Result<String> {
        Ok(self.node("Concat", xs, vec![attr_int("axis", axis)]))
    }

    pub fn flatten(&mut self, x: &str) -> Result<String> {
        Ok(self.node("Flatten", &[x], vec![attr_int("axis", 1)]))
    }

    /// Nearest-neighbour upsampling by 2 in both axes (pixel (y, x) from (y/2, x/2), as candle's
    /// `upsample_nearest2d`): Resize with asymmetric coordinates and floor rounding.
    pub fn upsample2x(&mut self, x: &str) -> Result<String> {
        let scales = self.name("scales");
        self.init_values(&scales, vec![4], vec![1.0, 1.0, 2.0, 2.0])?;
        let attrs = vec![
            attr_string("mode", "nearest"),
            attr_string("coordinate_transformation_mode", "asymmetric"),
            attr_string("nearest_mode", "floor"),
        ];
        Ok(self.node("Resize", &[x, "", &scales], attrs))
    }

    /// Declares `x` a graph output named `name` of `shape` (an Identity node renames it).
    pub fn output(&mut self, x: &str, name: &str, shape: &[i64]) -> Result<()> {
        self.node_to("Identity", &[x], vec![], name);
        self.outputs.push((name.into(), shape.to_vec()));
        Ok(())
    }

    /// `name` = x * scale, declared a graph output of shape (batch, 3).
    pub fn scale_to_output(&mut self, x: &str, scale: f32, name: &str) -> Result<()> {
        let c = self.name("scale");
        self.init_values(&c, vec![], vec![scale])?;
        self.node_to("Mul", &[x, &c], vec![], name);
        self.outputs.push((name.into(), vec![self.batch, 3]));
        Ok(())
    }

    /// The model: one input `input` of `input_shape`, the outputs declared so far, and the
    /// metadata (key, value) pairs.
    pub fn finish(self, input_shape: &[usize], metadata: &[(String, String)], doc: &str) -> pb::ModelProto {
        self.finish_named("dstcalib_sb", input_shape, metadata, doc)
    }

    pub fn finish_named(
        self,
        graph_name: &str,
        input_shape: &[usize],
        metadata: &[(String, String)],
        doc: &str,
    ) -> pb::ModelProto {
        let graph = pb::GraphProto {
            node: self.nodes,
            name: graph_name.into(),
            initializer: self.inits,
            input: vec![value_info("input", &input_shape.iter().map(|d| *d as i64).collect::<Vec<_>>())],
            output: self.outputs.iter().map(|(n, s)| value_info(n, s)).collect(),
            ..Default::default()
        };
        pb::ModelProto {
            ir_version: IR_VERSION,
            opset_import: vec![pb::OperatorSetIdProto { domain: String::new(), version: OPSET }],
            producer_name: "dstcalib_trainer".into(),
            producer_version: env!("CARGO_PKG_VERSION").into(),
            doc_string: doc.into(),
            graph: Some(graph),
            metadata_props: metadata
                .iter()
                .map(|(k, v)| pb::StringStringEntryProto { key: k.clone(), value: v.clone() })
                .collect(),
            ..Default::default()
        }
    }
}

/// Encodes a model as ONNX bytes.
pub fn encode(model: &pb::ModelProto) -> Vec<u8> {
    model.encode_to_vec()
}
