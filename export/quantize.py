"""Static int8 quantization (QDQ, per-channel weights) calibrated on survey crops.

Settings are explicit because depthwise nets like EfficientNet-Lite lose accuracy with careless
ones: per-channel vs per-tensor weights, the calibration method, `reduce_range` (7-bit weights,
needed on x86 CPUs without VNNI; this machine has VNNI, many ARM boards don't need it) and the
nodes kept in float are all options; bench/quant_ablation.py measures what each costs.

Calibration is run here rather than inside `quantize_static`, for two reasons measured on the
demo vessel: ORT's histogram calibrators (entropy, percentile) keep every activation of every
calibration image in memory before histogramming (256 crops at 320x320 were OOM-killed), and
`quantize_static` gives the entropy calibrator 128 bins for 128 quantized bins, so its KL
search has one candidate and it degenerates to a symmetric min-max. Here the histograms are
merged one batch at a time (memory of one batch) with `calib_bins` bins, and the ranges go to
`quantize_static` through its calibration cache (which also lets several settings share one
calibration)."""
from __future__ import annotations

import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

METHODS = ("minmax", "entropy", "percentile")
ACTIVATIONS = ("u8", "s8")
FORMATS = ("qdq", "qoperator")


@dataclass(frozen=True)
class QuantSettings:
    method: str = "minmax"
    per_channel: bool = True
    reduce_range: bool = False
    exclude: tuple[str, ...] = ()          # node names (or name prefixes) kept in float
    exclude_op_types: tuple[str, ...] = ()  # e.g. ("Sigmoid",)
    only_prefixes: tuple[str, ...] = ()     # quantize only nodes whose name starts so
    # The first N Conv nodes kept in float. 1 (the stem) by default: measured by
    # bench/quant_ablation.py on the demo vessel (2 shared cores, load 6-9, 1 thread):
    # fp32 31.3 ms; all-int8 18.1 ms (1.73x), R@1 60.9 vs 60.0, stage-2 mean +5.6 %;
    # float stem 17.9 ms (1.75x), R@1 60.2, stage-2 mean +3.0 % (inside the 5 % default).
    # The 3-channel stem is slower in int8 than in fp32 (ORT profile 1.4 vs 0.75 ms).
    float_first_convs: int = 1
    activation: str = "u8"                  # u8 (U8S8, the x86 VNNI fast path) or s8 (S8S8)
    activation_symmetric: bool = False
    quant_format: str = "qdq"               # qdq or qoperator (QLinearConv in the file)
    percentile: float = 99.999              # percentile calibration: kept share of values
    calib_bins: int = 2048                  # histogram bins (entropy, percentile)

    def to_dict(self) -> dict:
        return asdict(self)

    def check(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"calibration method {self.method!r}: use one of {METHODS}")
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation type {self.activation!r}: use one of {ACTIVATIONS}")
        if self.quant_format not in FORMATS:
            raise ValueError(f"quantization format {self.quant_format!r}: use one of {FORMATS}")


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


class _OneBatch:
    """A reader over a single batch: one histogram-calibrator pass holds one batch only."""

    def __init__(self, batch: dict):
        self._batch = batch

    def get_next(self):
        batch, self._batch = self._batch, None
        return batch


def _reader(calibration, input_name: str):
    if isinstance(calibration, np.ndarray):
        return ArrayCalibrationReader(input_name, calibration)
    return _DictReader(calibration)


def _op_types() -> list[str]:
    from onnxruntime.quantization.registry import QDQRegistry, QLinearOpsRegistry

    return sorted(set(QLinearOpsRegistry) | set(QDQRegistry))  # quantize_static's default


def calibrate(model_path: Path, calibration, settings: QuantSettings, cache_path: Path,
              input_name: str = "image") -> Path:
    """Activation ranges of `model_path` on the calibration data, written to `cache_path`
    (ORT's calibration-cache JSON) for `quantize_model`."""
    from onnxruntime.quantization.calibrate import (CalibrationMethod, TensorData, TensorsData,
                                                    create_calibrator, save_tensors_data)

    settings.check()
    method = {"minmax": CalibrationMethod.MinMax, "entropy": CalibrationMethod.Entropy,
              "percentile": CalibrationMethod.Percentile}[settings.method]
    extra = {"symmetric": settings.activation_symmetric}
    if settings.method == "minmax":
        extra["moving_average"] = True
    else:
        extra |= {"num_bins": settings.calib_bins, "num_quantized_bins": 128,
                  "percentile": settings.percentile}
    reader = _reader(calibration, input_name)
    with tempfile.TemporaryDirectory(prefix="proteus-calib-") as tmp:
        cal = create_calibrator(Path(model_path), _op_types(), str(Path(tmp) / "augmented.onnx"),
                                method, extra_options=extra)
        if settings.method == "minmax":
            cal.collect_data(reader)   # keeps only per-batch min/max: cheap
        else:
            while (batch := reader.get_next()) is not None:
                cal.collect_data(_OneBatch(batch))   # histograms merged batch by batch
        ranges = cal.compute_data()
        if settings.method != "minmax" and not settings.activation_symmetric:
            # The entropy threshold is symmetric about 0; clip it to the values seen so a
            # non-negative (ReLU6) tensor keeps all 256 levels for its positive side.
            seen = cal.collector.histogram_dict
            ranges = TensorsData(method, {
                name: TensorData(
                    lowest=np.maximum(d.lowest, seen[name][2]).astype(np.float32),
                    highest=np.minimum(d.highest, seen[name][3]).astype(np.float32))
                for name, d in ranges.data.items()})
        del cal
    save_tensors_data(ranges, cache_path)
    return Path(cache_path)


def _excluded_nodes(graph, settings: QuantSettings) -> list[str]:
    names = [n.name for n in graph.node if n.name.startswith(settings.exclude)]
    names += [n.name for n in graph.node if n.op_type in settings.exclude_op_types]
    names += [n.name for n in graph.node if n.op_type == "Conv"][:settings.float_first_convs]
    return sorted(set(names))


def quantize_model(fp32_path: Path, int8_path: Path, calibration: dict[str, np.ndarray] | np.ndarray | None,
                   settings: QuantSettings = QuantSettings(), input_name: str = "image",
                   ranges: Path | None = None) -> Path:
    """`calibration` is an image array for single-input models, or {input name: array} for
    stage 2 (all arrays with the same first dimension). `ranges`: a calibration cache from
    `calibrate` with the same method (then `calibration` may be None)."""
    import onnx
    from onnxruntime.quantization import QuantFormat, QuantType, quantize_static

    settings.check()
    graph = onnx.load(str(fp32_path)).graph
    only = [n.name for n in graph.node if n.name.startswith(settings.only_prefixes)] \
        if settings.only_prefixes else None
    act = {"u8": QuantType.QUInt8, "s8": QuantType.QInt8}[settings.activation]
    fmt = {"qdq": QuantFormat.QDQ, "qoperator": QuantFormat.QOperator}[settings.quant_format]
    from onnxruntime.quantization.calibrate import CalibrationMethod

    method = {"minmax": CalibrationMethod.MinMax, "entropy": CalibrationMethod.Entropy,
              "percentile": CalibrationMethod.Percentile}[settings.method]
    with tempfile.TemporaryDirectory(prefix="proteus-quant-") as tmp:
        if ranges is None:
            ranges = calibrate(fp32_path, calibration, settings, Path(tmp) / "ranges.json",
                               input_name)
        quantize_static(str(fp32_path), str(int8_path), None, quant_format=fmt,
                        op_types_to_quantize=_op_types(), activation_type=act,
                        weight_type=QuantType.QInt8, per_channel=settings.per_channel,
                        reduce_range=settings.reduce_range, calibrate_method=method,
                        nodes_to_exclude=_excluded_nodes(graph, settings),
                        nodes_to_quantize=only, calibration_cache_path=str(ranges),
                        extra_options={"ActivationSymmetric": settings.activation_symmetric})
    return Path(int8_path)


def session(path: Path, threads: int = 1):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
