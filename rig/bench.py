"""Benchmarks (measurements, not tests): print and write JSON."""

from __future__ import annotations

import os
import time

import numpy as np

from controller.stats import LATENCY_KEYS, summarise
from sim import MODELS


def _lat(fn, x, n: int = 5000, warm: int = 200) -> dict:
    for _ in range(warm):
        fn(x)
    ts = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        fn(x)
        ts[i] = time.perf_counter() - t0
    return summarise(ts * 1000.0, (*LATENCY_KEYS, "n"))


def bench_inference(n: int = 5000) -> dict:
    """Policy at batch 1 (and the segmenter on one frame, once one is shipped): ONNX Runtime vs torch."""
    import torch as th

    from controller.runtime import OnnxPolicy
    from export.policy import random_observations
    from sim.policies import TorchActorPolicy

    th.set_num_threads(1)
    out: dict = {"threads": 1, "cpu": os.cpu_count(), "note": "one intra-op thread, no spinning (controller.runtime)"}
    onnx_path, pt_path = MODELS / "policy-decoupled.onnx", MODELS / "policy-decoupled.pt"
    if onnx_path.exists() and pt_path.exists():
        ort_pol, torch_pol = OnnxPolicy(onnx_path), TorchActorPolicy(pt_path)
        obs = random_observations(ort_pol.layout, 1)[0]
        out["policy_onnx_ms"] = _lat(ort_pol, obs, n)
        out["policy_torch_ms"] = _lat(torch_pol, obs, n)
    else:
        out["policy_onnx_ms"] = out["policy_torch_ms"] = None
        out["policy_missing"] = "models/policy-decoupled.onnx/.pt not shipped"
    seg_onnx, seg_pt = MODELS / "segmenter.onnx", MODELS / "segmenter.pt"
    out["segmenter_onnx_ms"] = out["segmenter_torch_ms"] = None
    if seg_onnx.exists() and seg_pt.exists():
        from controller.segmentation import OnnxSegmenter, preprocess
        from sim.train_seg import load_segmenter

        rng = np.random.default_rng(0)
        frame = (rng.integers(0, 256, (480, 640, 3), dtype=np.uint8), rng.integers(300, 1500, (480, 640)).astype(np.uint16))
        ort_seg, torch_seg = OnnxSegmenter(seg_onnx, threads=1), load_segmenter(seg_pt)
        ort_seg2 = OnnxSegmenter(seg_onnx, threads=2)
        m = max(20, n // 50)  # a frame costs ~10^4 times a policy call

        def torch_logits(f):
            with th.inference_mode():
                return torch_seg(th.as_tensor(preprocess(*f)))

        out["segmenter_onnx_ms"] = _lat(lambda f: ort_seg.logits(*f), frame, m, warm=5)
        out["segmenter_torch_ms"] = _lat(torch_logits, frame, m, warm=5)
        out["segmenter_onnx_mask_ms"] = _lat(lambda f: ort_seg(*f), frame, m, warm=5)
        out["segmenter_onnx_segment_ms"] = _lat(lambda f: ort_seg.segment(*f), frame, m, warm=5)
        photo = rng.integers(0, 256, (1008, 756, 3), dtype=np.uint8)
        out["segmenter_onnx_photo_1008x756_ms"] = _lat(lambda f: ort_seg.segment(f), photo, m, warm=2)
        out["segmenter_onnx_2threads_ms"] = _lat(lambda f: ort_seg2.logits(*f), frame, m, warm=5)
        th.set_num_threads(2)
        out["segmenter_torch_2threads_ms"] = _lat(torch_logits, frame, m, warm=5)
        th.set_num_threads(1)
        out["segmenter_note"] = ("logits: resize + normalise + network on one 640x480 RGB-D frame; mask: also the "
                                 "bilinear upsampling and argmax to 640x480; segment: also the fruit instances and "
                                 "their ripeness; photo: segment of a 1008x756 colour photo (network at 512x384)")
    else:
        out["segmenter_missing"] = "models/segmenter.onnx or segmenter.pt not shipped"
    return out
