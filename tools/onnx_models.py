#!/usr/bin/env python3
"""ONNX files with the architecture of the networks dstcalib runs, random weights (seeded).

They exist to measure what inference costs per frame (tract against onnxruntime) and
to prove the depth stage loads a model of that shape; their outputs mean nothing.

  dav2s  Depth Anything V2 Small (Apache-2.0), the model a user brings for real cameras:
         ViT-S/14 encoder (384 wide, 12 blocks, 6 heads, LayerScale, cls token), DPT head
         (features 64, out channels 48/96/192/384 from blocks 2/5/8/11, four fusion blocks),
         input 1x3xHxW with H, W multiples of 14 (default 266x882, KITTI's aspect),
         ImageNet normalisation, relative disparity out [1, 1, H, W] (ReLU, >= 0).
  sb     the single-branch evaluation module of METHOD section 6 sized for CPU training
         (models/trainer trains its real counterpart): difference map 1x3x256x512 -> ResNet-18-style backbone at half
         width with a strided stem -> CBAM -> 5x5 block processing -> FC -> rotation [1, 3]
         (axis-angle, rad) and translation [1, 3] (m).
  matmul one 1x512x512 by 512x512 f32 MatMul: no convolution, no packing of ours, so its
         tract/onnxruntime ratio is the floor under every network's (the kernels themselves).

Usage:
  python3 tools/onnx_models.py dav2s --out DIR [--height 266 --width 882] [--seed 0]
  python3 tools/onnx_models.py sb --out DIR [--seed 0]
  python3 tools/onnx_models.py matmul --out DIR [--seed 0]
Writes DIR/<name>.onnx and, for dav2s, DIR/<name>.card.toml (dstcalib's model card).
Needs: pip install onnx numpy
"""

import argparse
import math
import os
import sys

import numpy as np

try:
    import onnx
    from onnx import TensorProto, helper, numpy_helper
except ImportError:  # pragma: no cover - said plainly to the user
    sys.exit("tools/onnx_models.py needs the onnx package: pip install onnx numpy")

OPSET = 17


class Graph:
    """A tiny builder: nodes, initialisers, unique names."""

    def __init__(self, seed):
        self.rng = np.random.default_rng(seed)
        self.nodes = []
        self.inits = []
        self.n = 0

    def name(self, base):
        self.n += 1
        return f"{base}_{self.n}"

    def const(self, array, base="c"):
        nm = self.name(base)
        self.inits.append(numpy_helper.from_array(np.asarray(array), nm))
        return nm

    def i64(self, values):
        return self.const(np.array(values, dtype=np.int64), "shape")

    def f32(self, values):
        return self.const(np.array(values, dtype=np.float32), "f")

    def op(self, op_type, inputs, n_out=1, **attrs):
        outs = [self.name(op_type.lower()) for _ in range(n_out)]
        self.nodes.append(helper.make_node(op_type, inputs, outs, **attrs))
        return outs[0] if n_out == 1 else outs

    # Layers, He/Xavier-scaled so activations stay finite through the depth of the net.
    def conv(self, x, cin, cout, k, stride=1, pad=None, bias=True, groups=1):
        kh, kw = (k, k) if isinstance(k, int) else k
        sh, sw = (stride, stride) if isinstance(stride, int) else stride
        if pad is None:
            pad = (kh // 2, kw // 2)
        fan_in = cin // groups * kh * kw
        w = self.rng.normal(0.0, math.sqrt(2.0 / fan_in), (cout, cin // groups, kh, kw)).astype(np.float32)
        ins = [x, self.const(w, "w")]
        if bias:
            ins.append(self.const(np.zeros(cout, np.float32), "b"))
        return self.op(
            "Conv", ins, kernel_shape=[kh, kw], strides=[sh, sw], pads=[pad[0], pad[1], pad[0], pad[1]], group=groups
        )

    def conv_t(self, x, cin, cout, k, stride):
        w = self.rng.normal(0.0, math.sqrt(1.0 / (cin * k * k)), (cin, cout, k, k)).astype(np.float32)
        b = np.zeros(cout, np.float32)
        return self.op("ConvTranspose", [x, self.const(w, "w"), self.const(b, "b")], kernel_shape=[k, k], strides=[stride, stride])

    def linear(self, x, cin, cout, bias=True):
        w = self.rng.normal(0.0, math.sqrt(1.0 / cin), (cin, cout)).astype(np.float32)
        y = self.op("MatMul", [x, self.const(w, "w")])
        if bias:
            y = self.op("Add", [y, self.const(np.zeros(cout, np.float32), "b")])
        return y

    def layer_norm(self, x, c):
        return self.op(
            "LayerNormalization",
            [x, self.const(np.ones(c, np.float32), "g"), self.const(np.zeros(c, np.float32), "b")],
            axis=-1,
            epsilon=1e-6,
        )

    def gelu(self, x):
        # The exact (erf) GELU as torch exports it at opset 17.
        e = self.op("Erf", [self.op("Div", [x, self.f32(math.sqrt(2.0))])])
        return self.op("Mul", [self.op("Mul", [x, self.op("Add", [e, self.f32(1.0)])]), self.f32(0.5)])

    def relu(self, x):
        return self.op("Relu", [x])

    def batch_norm(self, x, c):
        ones, zeros = np.ones(c, np.float32), np.zeros(c, np.float32)
        return self.op(
            "BatchNormalization",
            [x, self.const(ones), self.const(zeros), self.const(zeros), self.const(ones)],
            epsilon=1e-5,
        )

    def resize_to(self, x, h, w, channels):
        sizes = self.i64([1, channels, h, w])
        return self.op(
            "Resize", [x, "", "", sizes], mode="linear", coordinate_transformation_mode="align_corners"
        )

    def resize_x2(self, x):
        return self.op(
            "Resize",
            [x, "", self.f32([1.0, 1.0, 2.0, 2.0])],
            mode="linear",
            coordinate_transformation_mode="align_corners",
        )

    def save(self, path, name, inputs, outputs, metadata):
        graph = helper.make_graph(self.nodes, name, inputs, outputs, self.inits)
        model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="dstcalib-tools")
        model.ir_version = 8
        for k, v in metadata.items():
            entry = model.metadata_props.add()
            entry.key, entry.value = k, str(v)
        onnx.checker.check_model(model)
        onnx.save(model, path)


def dav2s(g, height, width):
    """Depth Anything V2 Small, as its DINOv2 encoder and DPT head are laid out."""
    if height % 14 or width % 14:
        sys.exit(f"dav2s: the input must be a multiple of 14 in both directions (got {height}x{width})")
    dim, heads, depth, mlp = 384, 6, 12, 1536
    ph, pw = height // 14, width // 14
    n = ph * pw
    x = "image"
    # Patch embedding: 14x14 stride-14 conv, flatten to tokens, cls token, position embedding.
    t = g.conv(x, 3, dim, 14, stride=14, pad=(0, 0))
    t = g.op("Transpose", [g.op("Reshape", [t, g.i64([1, dim, n])])], perm=[0, 2, 1])
    cls = g.const(g.rng.normal(0, 0.02, (1, 1, dim)).astype(np.float32), "cls")
    t = g.op("Concat", [cls, t], axis=1)
    pos = g.const(g.rng.normal(0, 0.02, (1, n + 1, dim)).astype(np.float32), "pos")
    t = g.op("Add", [t, pos])
    hd = dim // heads
    taps = []
    for blk in range(depth):
        h = g.layer_norm(t, dim)
        qkv = g.linear(h, dim, 3 * dim)
        qkv = g.op("Transpose", [g.op("Reshape", [qkv, g.i64([1, n + 1, 3, heads, hd])])], perm=[2, 0, 3, 1, 4])
        q, k, v = g.op("Split", [qkv, g.i64([1, 1, 1])], n_out=3, axis=0)
        q, k, v = (g.op("Squeeze", [a, g.i64([0])]) for a in (q, k, v))
        att = g.op("Mul", [g.op("MatMul", [q, g.op("Transpose", [k], perm=[0, 1, 3, 2])]), g.f32(hd**-0.5)])
        att = g.op("Softmax", [att], axis=-1)
        o = g.op("Transpose", [g.op("MatMul", [att, v])], perm=[0, 2, 1, 3])
        o = g.linear(g.op("Reshape", [o, g.i64([1, n + 1, dim])]), dim, dim)
        t = g.op("Add", [t, g.op("Mul", [o, g.f32(np.full(dim, 1.0, np.float32))])])  # LayerScale
        h = g.linear(g.gelu(g.linear(g.layer_norm(t, dim), dim, mlp)), mlp, dim)
        t = g.op("Add", [t, g.op("Mul", [h, g.f32(np.full(dim, 1.0, np.float32))])])
        if blk in (2, 5, 8, 11):
            taps.append(g.layer_norm(t, dim))
    # DPT head: tokens -> maps at four scales -> 64-channel fusion from coarse to fine.
    out_ch, feat = [48, 96, 192, 384], 64
    maps = []
    for i, tap in enumerate(taps):
        s = g.op("Slice", [tap, g.i64([1]), g.i64([n + 1]), g.i64([1])])
        m = g.op("Reshape", [g.op("Transpose", [s], perm=[0, 2, 1]), g.i64([1, dim, ph, pw])])
        m = g.conv(m, dim, out_ch[i], 1, pad=(0, 0))
        if i == 0:
            m = g.conv_t(m, out_ch[i], out_ch[i], 4, 4)
        elif i == 1:
            m = g.conv_t(m, out_ch[i], out_ch[i], 2, 2)
        elif i == 3:
            m = g.conv(m, out_ch[i], out_ch[i], 3, stride=2)
        maps.append(g.conv(m, out_ch[i], feat, 3, bias=False))
    sizes = [(ph * 4, pw * 4), (ph * 2, pw * 2), (ph, pw), ((ph + 1) // 2, (pw + 1) // 2)]

    def rcu(x):
        y = g.conv(g.relu(x), feat, feat, 3)
        y = g.conv(g.relu(y), feat, feat, 3)
        return g.op("Add", [x, y])

    path = None
    for i in (3, 2, 1, 0):
        if path is None:
            path = rcu(maps[i])
        else:
            up = g.resize_to(path, sizes[i][0], sizes[i][1], feat)
            path = rcu(g.op("Add", [up, rcu(maps[i])]))
        path = g.conv(path, feat, feat, 1, pad=(0, 0))
    path = g.resize_x2(path)
    y = g.conv(path, feat, feat // 2, 3)
    y = g.resize_to(y, height, width, feat // 2)
    y = g.relu(g.conv(y, feat // 2, 32, 3))
    y = g.relu(g.conv(y, 32, 1, 1, pad=(0, 0)))
    return x, y


def basic_block(g, x, cin, cout, stride):
    y = g.relu(g.batch_norm(g.conv(x, cin, cout, 3, stride=stride, bias=False), cout))
    y = g.batch_norm(g.conv(y, cout, cout, 3, bias=False), cout)
    if stride != 1 or cin != cout:
        x = g.batch_norm(g.conv(x, cin, cout, 1, stride=stride, pad=(0, 0), bias=False), cout)
    return g.relu(g.op("Add", [x, y]))


def sb(g):
    """The single-branch evaluation module (METHOD section 6)."""
    x = "diffmap"
    y = g.relu(g.batch_norm(g.conv(x, 3, 32, 7, stride=2, bias=False), 32))  # 128x256
    y = g.op("MaxPool", [y], kernel_shape=[3, 3], strides=[2, 2], pads=[1, 1, 1, 1])  # 64x128
    c = 32
    for cout, stride in ((32, 1), (64, 2), (128, 2), (256, 2)):  # -> 8x16
        y = basic_block(g, y, c, cout, stride)
        y = basic_block(g, y, cout, cout, 1)
        c = cout
    # CBAM: channel attention (shared MLP over avg and max pools), then spatial attention.
    w1 = g.rng.normal(0, math.sqrt(2.0 / c), (c // 16, c, 1, 1)).astype(np.float32)
    w2 = g.rng.normal(0, math.sqrt(1.0 / (c // 16)), (c, c // 16, 1, 1)).astype(np.float32)
    w1n, w2n = g.const(w1, "w"), g.const(w2, "w")

    def mlp(v):
        return g.op("Conv", [g.relu(g.op("Conv", [v, w1n])), w2n])

    ca = g.op("Sigmoid", [g.op("Add", [mlp(g.op("GlobalAveragePool", [y])), mlp(g.op("GlobalMaxPool", [y]))])])
    y = g.op("Mul", [y, ca])
    sa_in = g.op(
        "Concat",
        [g.op("ReduceMean", [y], axes=[1], keepdims=1), g.op("ReduceMax", [y], axes=[1], keepdims=1)],
        axis=1,
    )
    y = g.op("Mul", [y, g.op("Sigmoid", [g.conv(sa_in, 2, 1, 7)])])
    # Block processing: the 8x16 map resampled to 10x20, one small conv per 2x4 block -> 5x5.
    y = g.resize_to(y, 10, 20, c)
    y = g.relu(g.conv(y, c, 32, (2, 4), stride=(2, 4), pad=(0, 0)))
    y = g.op("Reshape", [y, g.i64([1, 32 * 25])])
    y = g.relu(g.linear(y, 32 * 25, 512))
    y = g.relu(g.linear(y, 512, 256))
    rot = g.op("Mul", [g.linear(g.relu(g.linear(y, 256, 128)), 128, 3), g.f32(0.01)])
    trans = g.op("Mul", [g.linear(g.relu(g.linear(y, 256, 128)), 128, 3), g.f32(0.01)])
    return x, rot, trans


CARD = """# Model card written by tools/onnx_models.py: the Depth Anything V2 Small architecture with
# RANDOM weights (seed {seed}). For measuring inference cost only: its depth means nothing.
id = "dav2s_random_{height}x{width}"
licence = "Apache-2.0 (architecture of Depth Anything V2 Small); random weights"

[input]
width = {width}
height = {height}
layout = "nchw"
colour = "rgb"
scale = 0.00392156862745098
mean = [0.485, 0.456, 0.406]
std = [0.229, 0.224, 0.225]
resize = "stretch"

[output]
# [1, 1, H, W], relative disparity (larger = nearer), as Depth Anything V2 outputs.
kind = "disparity"
sign = 1.0
"""


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model", choices=["dav2s", "sb", "matmul"])
    ap.add_argument("--out", required=True, help="folder for <name>.onnx (and the card)")
    ap.add_argument("--height", type=int, default=266)
    ap.add_argument("--width", type=int, default=882)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    g = Graph(a.seed)
    meta = {"generator": "dstcalib tools/onnx_models.py", "weights": f"random, seed {a.seed}"}
    if a.model == "dav2s":
        x, y = dav2s(g, a.height, a.width)
        name = f"dav2s_random_{a.height}x{a.width}"
        path = os.path.join(a.out, name + ".onnx")
        g.save(
            path,
            name,
            [helper.make_tensor_value_info(x, TensorProto.FLOAT, [1, 3, a.height, a.width])],
            [helper.make_tensor_value_info(y, TensorProto.FLOAT, [1, 1, a.height, a.width])],
            {**meta, "architecture": "Depth Anything V2 Small (ViT-S/14 + DPT)"},
        )
        with open(os.path.join(a.out, name + ".card.toml"), "w") as f:
            f.write(CARD.format(seed=a.seed, height=a.height, width=a.width))
    elif a.model == "matmul":
        # One 512x512 by 512x512 f32 product and nothing else: the floor of every network's
        # tract/onnxruntime ratio, since it has no convolution, packing or op of ours.
        n = 512
        w = g.const((g.rng.standard_normal((n, n)) / math.sqrt(n)).astype(np.float32), "w")
        x = "x"
        y = g.op("MatMul", [x, w])
        name = "matmul_512"
        path = os.path.join(a.out, name + ".onnx")
        g.save(
            path,
            name,
            [helper.make_tensor_value_info(x, TensorProto.FLOAT, [1, n, n])],
            [helper.make_tensor_value_info(y, TensorProto.FLOAT, [1, n, n])],
            {**meta, "architecture": "one MatMul, 1x512x512 by 512x512 (134 M multiply-adds)"},
        )
    else:
        x, rot, trans = sb(g)
        name = "sb_random_256x512"
        path = os.path.join(a.out, name + ".onnx")
        g.save(
            path,
            name,
            [helper.make_tensor_value_info(x, TensorProto.FLOAT, [1, 3, 256, 512])],
            [
                helper.make_tensor_value_info(rot, TensorProto.FLOAT, [1, 3]),
                helper.make_tensor_value_info(trans, TensorProto.FLOAT, [1, 3]),
            ],
            {**meta, "architecture": "single-branch evaluation module (METHOD 6)", "input": "difference map 3x256x512"},
        )
    print(path)


if __name__ == "__main__":
    main()
