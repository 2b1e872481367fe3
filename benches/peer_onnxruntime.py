#!/usr/bin/env python3
"""The project's two ResNet34 trunks against onnxruntime on the same weights, inputs and cores.

Builds the camera and LiDAR trunks (stem, max-pool, layer1..layer4; BatchNorm folded, as the
project folds it) as ONNX graphs from the project's own weights file, checks onnxruntime's
outputs against `drama bench trunks`, then times, in interleaved rounds on this machine:

  * onnxruntime (fp32, ORT_ENABLE_ALL, N intra-op threads): the two trunks alone,
  * the project: the same two trunks (`drama bench trunks`, fp32 and bf16),
  * the project: the whole DRAMA forward pass, trajectory only (`drama bench model`),

each as the median of in-process runs after a warm-up, and prints per-round ratios.

Needs numpy, onnx and onnxruntime (PyPI); the build and the tests do not.

    cargo build --release --bin drama
    pip install numpy onnx onnxruntime
    python3 benches/peer_onnxruntime.py --rounds 3
"""

import argparse
import json
import os
import statistics
import struct
import subprocess
import sys
import tempfile
import time

import numpy as np
import onnx
import onnxruntime as ort
from onnx import TensorProto, helper, numpy_helper

BLOCKS = [3, 4, 6, 3]
CHANNELS = [64, 128, 256, 512]


def read_safetensors(path):
    with open(path, "rb") as f:
        n = struct.unpack("<Q", f.read(8))[0]
        header = json.loads(f.read(n))
        data = f.read()
    out = {}
    for name, meta in header.items():
        if name == "__metadata__":
            continue
        dtype = {"F32": "<f4", "I64": "<i8"}.get(meta["dtype"])
        if dtype is None:
            raise SystemExit(f"{name}: dtype {meta['dtype']} not handled")
        a, b = meta["data_offsets"]
        out[name] = np.frombuffer(data[a:b], dtype=dtype).reshape(meta["shape"])
    return out


def write_safetensors(path, tensors):
    header, blobs, offset = {}, [], 0
    for name, arr in tensors.items():
        raw = np.ascontiguousarray(arr, dtype="<f4").tobytes()
        header[name] = {"dtype": "F32", "shape": list(arr.shape), "data_offsets": [offset, offset + len(raw)]}
        blobs.append(raw)
        offset += len(raw)
    h = json.dumps(header).encode()
    h += b" " * ((8 - len(h) % 8) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(h)))
        f.write(h)
        for raw in blobs:
            f.write(raw)


def trunk_graph(w, prefix, in_ch, h, wd, batch):
    """ResNet34 trunk (timm names under `prefix`) with BatchNorm folded into each convolution."""
    nodes, inits = [], []
    counter = [0]

    def fresh(tag):
        counter[0] += 1
        return f"{tag}_{counter[0]}"

    def conv_bn(x, conv, bn, stride, pad):
        wt = w[f"{prefix}.{conv}.weight"].astype(np.float64)
        g, b = w[f"{prefix}.{bn}.weight"], w[f"{prefix}.{bn}.bias"]
        m, v = w[f"{prefix}.{bn}.running_mean"], w[f"{prefix}.{bn}.running_var"]
        scale = g / np.sqrt(v.astype(np.float64) + 1e-5)
        wf = (wt * scale[:, None, None, None]).astype(np.float32)
        bf = (b - m * scale).astype(np.float32)
        wn, bname, y = fresh("w"), fresh("b"), fresh("conv")
        inits.extend([numpy_helper.from_array(wf, wn), numpy_helper.from_array(bf, bname)])
        k = wf.shape[2]
        nodes.append(helper.make_node("Conv", [x, wn, bname], [y], kernel_shape=[k, k], strides=[stride, stride],
                                      pads=[pad] * 4))
        return y

    def relu(x):
        y = fresh("relu")
        nodes.append(helper.make_node("Relu", [x], [y]))
        return y

    x = relu(conv_bn("input", "conv1", "bn1", 2, 3))
    y = fresh("pool")
    nodes.append(helper.make_node("MaxPool", [x], [y], kernel_shape=[3, 3], strides=[2, 2], pads=[1, 1, 1, 1]))
    x = y
    for s, n in enumerate(BLOCKS):
        for i in range(n):
            p = f"layer{s + 1}.{i}"
            stride = 2 if (s > 0 and i == 0) else 1
            t = relu(conv_bn(x, f"{p}.conv1", f"{p}.bn1", stride, 1))
            t = conv_bn(t, f"{p}.conv2", f"{p}.bn2", 1, 1)
            sc = conv_bn(x, f"{p}.downsample.0", f"{p}.downsample.1", stride, 0) if f"{prefix}.{p}.downsample.0.weight" in w else x
            a = fresh("add")
            nodes.append(helper.make_node("Add", [t, sc], [a]))
            x = relu(a)
    nodes.append(helper.make_node("Identity", [x], ["output"]))
    graph = helper.make_graph(
        nodes, prefix, [helper.make_tensor_value_info("input", TensorProto.FLOAT, [batch, in_ch, h, wd])],
        [helper.make_tensor_value_info("output", TensorProto.FLOAT, None)], inits)
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])


def session(model, threads):
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])


def drama(binary, *args, env=None):
    out = subprocess.run([binary, *args], check=True, capture_output=True, text=True, env=env)
    return json.loads(out.stdout)


def rel_err(a, b):
    return float(np.max(np.abs(a - b)) / max(float(np.max(np.abs(b))), 1e-12))


class Setup:
    """What both peer scripts share: the arguments, the weights (made by `drama model init` unless given),
    random inputs written where `drama bench trunks` reads them, and the environment for the project's runs."""

    def __init__(self, doc, prefix):
        ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
        ap.add_argument("--drama", default="target/release/drama")
        ap.add_argument("--weights", help="safetensors weights (default: `drama model init`, seed 0)")
        ap.add_argument("--variant", default="drama")
        ap.add_argument("--batch", type=int, default=1)
        ap.add_argument("--threads", type=int, default=2)
        ap.add_argument("--rounds", type=int, default=3)
        ap.add_argument("--iterations", type=int, default=5, help="timed runs per measurement")
        self.args = args = ap.parse_args()
        self.tmp = tempfile.mkdtemp(prefix=prefix)
        self.weights = args.weights
        if not self.weights:
            self.weights = os.path.join(self.tmp, "weights.safetensors")
            drama(args.drama, "model", "init", "--variant", args.variant, "--seed", "0", "--out", self.weights)
        self.w = read_safetensors(self.weights)
        rng = np.random.default_rng(1)
        self.cam = rng.random((args.batch, 3, 256, 1024), dtype=np.float32)
        self.lid_ch = self.w["_backbone.lidar_encoder.conv1.weight"].shape[1]
        self.lid = rng.random((args.batch, self.lid_ch, 256, 256), dtype=np.float32)
        self.inputs = os.path.join(self.tmp, "inputs.safetensors")
        write_safetensors(self.inputs, {"camera_feature": self.cam, "lidar_feature": self.lid})
        self.env = dict(os.environ, RAYON_NUM_THREADS=str(args.threads))

    def trunks(self, *extra):
        """`drama bench trunks` on these weights and inputs."""
        a = self.args
        return drama(a.drama, "bench", "trunks", "--variant", a.variant, "--weights", self.weights, "--input",
                     self.inputs, *extra, env=self.env)

    def whole(self):
        """Plan-only ms per sample of the whole network, per setting (`drama bench model`)."""
        a = self.args
        m = drama(a.drama, "bench", "model", "--variants", a.variant, "--batch-sizes", str(a.batch), "--iterations",
                  str(a.iterations), "--conv-backends", "nhwc", "--precisions", "fp32,bf16", env=self.env)
        return {x["setting"]: x["trajectory_only_ms_per_sample"] for x in m["results"]}

    def trunk_times(self):
        """Median ms per sample of the project's trunks, per setting."""
        t = self.trunks("--iterations", str(self.args.iterations), "--precisions", "fp32,bf16")
        return {x["setting"]: x["ms_per_sample_median"] for x in t["results"]}

    def project_outputs(self, precision):
        """The project's trunk outputs at `precision`: (image, LiDAR)."""
        out = os.path.join(self.tmp, f"project-{precision}.safetensors")
        self.trunks("--output", out, "--iterations", "1", "--precisions", precision)
        r = read_safetensors(out)
        return r["image_features"], r["lidar_features"]


def main():
    st = Setup(__doc__, "drama-peer-ort-")
    args, w, cam, lid, lid_ch = st.args, st.w, st.cam, st.lid, st.lid_ch
    img_s = session(trunk_graph(w, "_backbone.image_encoder", 3, 256, 1024, args.batch), args.threads)
    lid_s = session(trunk_graph(w, "_backbone.lidar_encoder", lid_ch, 256, 256, args.batch), args.threads)

    def run_ort():
        return img_s.run(None, {"input": cam})[0], lid_s.run(None, {"input": lid})[0]

    ri, rl = st.project_outputs("fp32")
    oi, ol = run_ort()
    err = {"image": rel_err(ri, oi), "lidar": rel_err(rl, ol)}
    print(f"outputs: project nhwc-fp32 vs onnxruntime, max relative difference: image {err['image']:.2e}, "
          f"LiDAR {err['lidar']:.2e}")
    if max(err.values()) > 1e-4:
        sys.exit("the project's trunks and onnxruntime's disagree")

    rows = []
    for rnd in range(args.rounds):
        trunks = st.trunk_times()
        whole = st.whole()
        run_ort()
        times = []
        for _ in range(args.iterations):
            t0 = time.perf_counter()
            run_ort()
            times.append((time.perf_counter() - t0) * 1e3 / args.batch)
        o = statistics.median(times)
        row = {"round": rnd + 1, "ort_trunks_ms": o, **{f"trunks_{k}_ms": v for k, v in trunks.items()},
               **{f"whole_{k}_ms": v for k, v in whole.items()}}
        rows.append(row)
        def ms(v):
            # bf16 is absent where the CPU has no bf16 kernel (the model then runs fp32)
            return "n/a" if v is None else f"{v:.1f} ms"

        print(f"round {rnd + 1}: onnxruntime trunks {o:.1f} ms | project trunks fp32 {ms(trunks.get('nhwc-fp32'))}, "
              f"bf16 {ms(trunks.get('nhwc-bf16'))} | project whole DRAMA fp32 {ms(whole.get('nhwc-fp32'))}, "
              f"bf16 {ms(whole.get('nhwc-bf16'))}")
        for k in ("trunks_nhwc-fp32_ms", "trunks_nhwc-bf16_ms", "whole_nhwc-fp32_ms", "whole_nhwc-bf16_ms"):
            if k in row:
                print(f"    ratio {k[:-3]} / onnxruntime trunks = {row[k] / o:.2f}")
    print(json.dumps({"batch": args.batch, "threads": args.threads, "onnxruntime": ort.__version__,
                      "outputs_max_rel_diff": err, "rounds": rows}, indent=1))


if __name__ == "__main__":
    main()
