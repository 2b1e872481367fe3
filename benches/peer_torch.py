#!/usr/bin/env python3
"""The project's two ResNet34 trunks against PyTorch on the same weights, inputs and cores.

PyTorch runs the trunks (BatchNorm folded, eval, `inference_mode`) in fp32 and in bf16 autocast with
`channels_last`, which uses oneDNN's AMX kernels on CPUs that have them. The script checks

  * fp32: the project's `nhwc-fp32` trunks equal torch's fp32 (relative difference),
  * bf16: how far torch's bf16 autocast and the project's `nhwc-bf16` trunks each land from a float64
    reference computed by torch on the same weights and inputs,

then times, in interleaved rounds: torch fp32 and bf16 (in-process medians), the project's trunks
(`drama bench trunks`) and the whole DRAMA forward (`drama bench model`, trajectory only), and prints the
per-round ratios.

Needs numpy and torch (PyPI; the default wheel is large); the build and the tests do not.

    cargo build --release --bin drama
    pip install numpy torch
    python3 benches/peer_torch.py --rounds 3
"""

import json
import os
import statistics
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from peer_onnxruntime import BLOCKS, Setup, rel_err  # noqa: E402


class Trunk(torch.nn.Module):
    """A timm ResNet34 trunk (names under `prefix`) with BatchNorm folded into the convolutions."""

    def __init__(self, w, prefix, dtype=torch.float32):
        super().__init__()
        self.convs = torch.nn.ModuleDict()
        self.plan = []

        def conv_bn(conv, bn, stride, pad):
            wt = torch.from_numpy(w[f"{prefix}.{conv}.weight"].copy()).double()
            g, b, m, v = (torch.from_numpy(w[f"{prefix}.{bn}.{k}"].copy()).double()
                          for k in ("weight", "bias", "running_mean", "running_var"))
            scale = g / torch.sqrt(v + 1e-5)
            c = torch.nn.Conv2d(wt.shape[1], wt.shape[0], wt.shape[2], stride, pad, bias=True)
            c.weight.data = (wt * scale[:, None, None, None]).to(dtype)
            c.bias.data = (b - m * scale).to(dtype)
            key = conv.replace(".", "_")
            self.convs[key] = c
            return key

        self.stem = conv_bn("conv1", "bn1", 2, 3)
        for s, n in enumerate(BLOCKS):
            for i in range(n):
                p = f"layer{s + 1}.{i}"
                stride = 2 if (s > 0 and i == 0) else 1
                ds = (conv_bn(f"{p}.downsample.0", f"{p}.downsample.1", stride, 0)
                      if f"{prefix}.{p}.downsample.0.weight" in w else None)
                self.plan.append((conv_bn(f"{p}.conv1", f"{p}.bn1", stride, 1), conv_bn(f"{p}.conv2", f"{p}.bn2", 1, 1), ds))

    def forward(self, x):
        x = torch.relu(self.convs[self.stem](x))
        x = torch.nn.functional.max_pool2d(x, 3, 2, 1)
        for c1, c2, ds in self.plan:
            y = self.convs[c2](torch.relu(self.convs[c1](x)))
            x = torch.relu(y + (self.convs[ds](x) if ds else x))
        return x


def timed(fn, iterations):
    fn()
    times = []
    for _ in range(iterations):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def main():
    st = Setup(__doc__, "drama-peer-torch-")
    args, w = st.args, st.w
    torch.set_num_threads(args.threads)
    cam, lid = st.cam, st.lid
    project_outputs = st.project_outputs

    trunks = {}
    for dtype in (torch.float32, torch.float64):
        trunks[dtype] = (Trunk(w, "_backbone.image_encoder", dtype).eval(), Trunk(w, "_backbone.lidar_encoder", dtype).eval())
    cam_t, lid_t = torch.from_numpy(cam), torch.from_numpy(lid)
    cam_cl, lid_cl = cam_t.to(memory_format=torch.channels_last), lid_t.to(memory_format=torch.channels_last)
    img32, lid32 = trunks[torch.float32]
    img32_cl = Trunk(w, "_backbone.image_encoder").eval().to(memory_format=torch.channels_last)
    lid32_cl = Trunk(w, "_backbone.lidar_encoder").eval().to(memory_format=torch.channels_last)

    def torch_fp32():
        with torch.inference_mode():
            return img32_cl(cam_cl), lid32_cl(lid_cl)

    def torch_bf16():
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
            return img32_cl(cam_cl), lid32_cl(lid_cl)

    with torch.inference_mode():
        ref = [t.numpy() for t in (trunks[torch.float64][0](cam_t.double()), trunks[torch.float64][1](lid_t.double()))]
    t32 = [t.float().numpy() for t in torch_fp32()]
    tbf = [t.float().numpy() for t in torch_bf16()]
    p32 = project_outputs("fp32")
    pbf = project_outputs("bf16")
    acc = {
        "project_fp32_vs_torch_fp32": [rel_err(p, t) for p, t in zip(p32, t32)],
        "torch_fp32_vs_float64": [rel_err(t, r) for t, r in zip(t32, ref)],
        "project_fp32_vs_float64": [rel_err(p, r) for p, r in zip(p32, ref)],
        "torch_bf16_vs_float64": [rel_err(t, r) for t, r in zip(tbf, ref)],
        "project_bf16_vs_float64": [rel_err(p, r) for p, r in zip(pbf, ref)],
    }
    for k, (ei, el) in acc.items():
        print(f"max relative difference, {k}: image {ei:.2e}, LiDAR {el:.2e}")

    rows = []
    for rnd in range(args.rounds):
        proj = st.trunk_times()
        whole = st.whole()
        f32 = timed(torch_fp32, args.iterations) / args.batch
        bf = timed(torch_bf16, args.iterations) / args.batch
        row = {"round": rnd + 1, "torch_fp32_trunks_ms": f32, "torch_bf16_trunks_ms": bf,
               **{f"trunks_{k}_ms": v for k, v in proj.items()}, **{f"whole_{k}_ms": v for k, v in whole.items()}}
        rows.append(row)
        print(f"round {rnd + 1}: torch trunks fp32 {f32:.1f}, bf16 {bf:.1f} ms | project trunks fp32 "
              f"{proj.get('nhwc-fp32', 0):.1f}, bf16 {proj.get('nhwc-bf16', 0):.1f} ms | project whole DRAMA fp32 "
              f"{whole.get('nhwc-fp32', 0):.1f}, bf16 {whole.get('nhwc-bf16', 0):.1f} ms")
        for k, base in (("trunks_nhwc-fp32_ms", f32), ("whole_nhwc-fp32_ms", f32), ("trunks_nhwc-bf16_ms", bf),
                        ("whole_nhwc-bf16_ms", bf)):
            if k in row:
                which = "fp32" if "fp32" in k else "bf16"
                print(f"    ratio {k[:-3]} / torch {which} trunks = {row[k] / base:.2f}")
    print(json.dumps({"batch": args.batch, "threads": args.threads, "torch": torch.__version__, "accuracy": acc,
                      "rounds": rows}, indent=1))


if __name__ == "__main__":
    main()
