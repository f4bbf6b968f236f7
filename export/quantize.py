"""Static int8 quantization (QDQ, per-channel weights) calibrated on survey crops.

Settings are explicit because depthwise nets like EfficientNet-Lite lose accuracy with careless
ones: per-channel vs per-tensor weights, the calibration method, `reduce_range` (7-bit weights,
needed on x86 CPUs without VNNI; this machine has VNNI, many ARM boards don't need it) and the
nodes kept in float are all options, and export measures what each costs."""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

METHODS = ("minmax", "entropy", "percentile")


@dataclass(frozen=True)
class QuantSettings:
    method: str = "minmax"
    per_channel: bool = True
    reduce_range: bool = False
    exclude: tuple[str, ...] = ()          # node names kept in float
    exclude_op_types: tuple[str, ...] = ()  # e.g. ("Sigmoid",)
    only_prefixes: tuple[str, ...] = ()     # quantize only nodes whose name starts so

    def to_dict(self) -> dict:
        return asdict(self)


class ArrayCalibrationReader:
    """Feeds calibration images one batch at a time to the ONNX Runtime calibrator."""

    def __init__(self, input_name: str, images: np.ndarray, batch: int = 8):
        self.input_name, self.images, self.batch = input_name, images, batch
        self._pos = 0

    def get_next(self):
        if self._pos >= len(self.images):
            return None
        chunk = self.images[self._pos:self._pos + self.batch]
        self._pos += self.batch
        return {self.input_name: np.ascontiguousarray(chunk, dtype=np.float32)}

    def rewind(self):
        self._pos = 0


def quantize_model(fp32_path: Path, int8_path: Path, calibration: dict[str, np.ndarray] | np.ndarray,
                   settings: QuantSettings = QuantSettings(), input_name: str = "image") -> Path:
    """`calibration` is an image array for single-input models, or {input name: array} for
    stage 2 (all arrays with the same first dimension)."""
    import onnx
    from onnxruntime.quantization import (CalibrationMethod, QuantFormat, QuantType,
                                          quantize_static)

    if settings.method not in METHODS:
        raise ValueError(f"calibration method {settings.method!r}: use one of {METHODS}")
    method = {"minmax": CalibrationMethod.MinMax, "entropy": CalibrationMethod.Entropy,
              "percentile": CalibrationMethod.Percentile}[settings.method]
    if isinstance(calibration, np.ndarray):
        reader = ArrayCalibrationReader(input_name, calibration)
    else:
        reader = _DictReader(calibration)
    graph = onnx.load(str(fp32_path)).graph
    exclude = list(settings.exclude)
    exclude += [n.name for n in graph.node if n.op_type in settings.exclude_op_types]
    only = [n.name for n in graph.node if n.name.startswith(settings.only_prefixes)] \
        if settings.only_prefixes else None
    quantize_static(str(fp32_path), str(int8_path), reader, quant_format=QuantFormat.QDQ,
                    activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                    per_channel=settings.per_channel, reduce_range=settings.reduce_range,
                    calibrate_method=method, nodes_to_exclude=exclude, nodes_to_quantize=only,
                    extra_options={"CalibMovingAverage": settings.method == "minmax"})
    return Path(int8_path)


class _DictReader:
    def __init__(self, arrays: dict[str, np.ndarray], batch: int = 8):
        self.arrays, self.batch = arrays, batch
        self.n = len(next(iter(arrays.values())))
        self._pos = 0

    def get_next(self):
        if self._pos >= self.n:
            return None
        s = slice(self._pos, self._pos + self.batch)
        self._pos += self.batch
        return {k: np.ascontiguousarray(v[s], dtype=np.float32) for k, v in self.arrays.items()}

    def rewind(self):
        self._pos = 0


def session(path: Path, threads: int = 1):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
