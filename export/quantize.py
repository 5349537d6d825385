"""8-bit segmenter: static post-training quantisation of an exported ONNX segmenter.

Weights become int8 per output channel, activations uint8 with scales calibrated on real inputs
(rendered frames and, when given, labelled photos, through the same `preprocess` the robot runs).
The graph is QDQ (quantise/dequantise pairs around each convolution), which ONNX Runtime fuses
into integer convolutions on x86 CPUs. Input, outputs, dynamic sizes and metadata stay those of
the float model, so the runtime opens either the same way.
"""

from __future__ import annotations

import tempfile
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import onnx

from controller.segmentation import preprocess


class _Frames:
    """onnxruntime's CalibrationDataReader protocol over preprocessed inputs."""

    def __init__(self, inputs: list[np.ndarray]) -> None:
        self._it = iter(inputs)

    def get_next(self) -> dict | None:
        x = next(self._it, None)
        return None if x is None else {"image": x}


def quantize_segmenter(src: Path, dst: Path, frames: Iterable[tuple[np.ndarray, np.ndarray | None]]) -> dict:
    """Write the int8 version of ONNX segmenter `src` to `dst`, calibrated on (rgb, depth) `frames`
    (depth None for a photo); the metadata of `src` is carried over. Returns what was done."""
    from onnxruntime.quantization import QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    inputs = [preprocess(rgb, depth).copy() for rgb, depth in frames]
    if not inputs:
        raise ValueError("quantisation needs at least one calibration frame")
    with tempfile.TemporaryDirectory() as tmp:
        pre = Path(tmp) / "pre.onnx"
        quant_pre_process(str(src), str(pre))
        quantize_static(str(pre), str(dst), _Frames(inputs), quant_format=QuantFormat.QDQ,
                        activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8, per_channel=True)
    meta = {p.key: p.value for p in onnx.load(str(src)).metadata_props}
    m = onnx.load(str(dst))
    del m.metadata_props[:]
    for k, v in meta.items():
        m.metadata_props.add(key=k, value=v)
    onnx.checker.check_model(m)
    onnx.save(m, str(dst))
    return {"precision": "int8", "method": "static post-training quantisation, QDQ, per-channel int8 weights, "
                                          "uint8 activations (onnxruntime.quantization, MinMax calibration)",
            "calibration_frames": len(inputs)}
