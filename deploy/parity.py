"""Platform parity: does a bundle compute on this machine what it computes on another?

ONNX Runtime's int8 kernels differ between CPUs (x86 VNNI or not, ARM64 with or without the
dot-product instructions), and so may numpy's and OpenCV's builds. A parity *record* is what one
machine computes from a bundle's recorded frames: the stage-1 descriptor of every query view of
the selftest frames, the descriptors of the map crops cut from those panoramas at every map yaw
(their top-1 map row), and the localizer's result per frame (top-1 reference, stage-2
position), with the sha256 of each stage-1 input (whether decoding and cropping gave the same
bytes). `compare` scores a record against one made elsewhere:

    descriptor cosine >= 0.999 (every selftest view and map crop), the same top-1 references,
    positions within 1 cm.

`proteus-edge selftest --parity-record FILE` writes a record (on the machine export validated
the bundle on); `selftest --parity FILE` computes this machine's and compares, the comparison
going into the selftest report, which `proteus-edge bundle add-parity` records in the manifest.
"""
from __future__ import annotations

import hashlib
import platform
import time
from pathlib import Path

import cv2
import numpy as np
import onnxruntime as ort

from proteus_edge.calib.equirect import CropSpec
from proteus_edge.core.bundle import STAGE1_INPUT, STAGE1_OUTPUTS
from proteus_edge.core.errors import UserError
from proteus_edge.core.report import cpu_info, read_json

RECORD_FORMAT = "proteus-edge-parity/1"
MIN_COSINE = 0.999
MAX_POSITION_DIFF_M = 0.01
# what must be the same bytes on both machines for the comparison to mean anything
MODEL_FILES = ("stage1.onnx", "stage2.onnx", "map.npz")


def platform_info(label: str | None = None) -> dict:
    return {"machine": platform.machine(), "system": platform.system(),
            "python": platform.python_version(), "cpu": cpu_info()["model"], "label": label,
            "numpy": np.__version__, "onnxruntime": ort.__version__, "opencv": cv2.__version__}


def _vec(a: np.ndarray) -> list[float]:
    return [round(float(v), 7) for v in np.asarray(a, np.float64).ravel()]


def record(localizer, frames, metas, label: str | None = None) -> dict:
    """This machine's parity record of `localizer`'s bundle on its selftest `frames` (Frames,
    with the manifest's `metas`): localized from a reset track, as the selftest's first round."""
    bundle = localizer.bundle
    t0 = time.monotonic()
    localizer.reset()
    out = []
    map_crops = []
    yaws = sorted({int(y) for y in np.unique(localizer.yaw)})
    crop_search = localizer._searcher(1)     # exact search over the map's crop descriptors
    spec0 = localizer.spec0
    buf = np.empty((spec0.height, spec0.width, 3), np.uint8)
    for frame, meta in zip(frames, metas):
        batch, _ = localizer.stage1_input(frame)
        desc, _ = localizer.stage1.run(list(STAGE1_OUTPUTS), {STAGE1_INPUT: batch})
        est = localizer.localize(frame)
        out.append({"image": meta["image"], "descriptors": [_vec(d) for d in desc],
                    "input_sha256": hashlib.sha256(batch.tobytes()).hexdigest(),
                    "reference_index": est.reference_index, "reference_id": est.reference_id,
                    "x": est.x, "y": est.y, "status": est.status, "stage2_ran": est.stage2_ran})
        if frame.kind != "pano":
            continue
        # the map's crops of this panorama, cut as the map's geometry has them
        for yaw in yaws:
            spec = CropSpec(float(yaw), spec0.pitch_deg, spec0.hfov_deg, spec0.width,
                            spec0.height)
            localizer._cut_pano(frame.image, spec, buf)
            x = cv2.cvtColor(buf, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0
            d, _ = localizer.stage1.run(list(STAGE1_OUTPUTS),
                                        {STAGE1_INPUT: x.transpose(2, 0, 1)[None]})
            q = d[0] / max(float(np.linalg.norm(d[0])), 1e-12)
            map_crops.append({"image": meta["image"], "yaw": yaw, "descriptor": _vec(d[0]),
                              "input_sha256": hashlib.sha256(x.tobytes()).hexdigest(),
                              "top1": int(crop_search.search(q, 1)[0][0])})
    # as verified when the bundle was loaded
    listed = bundle.manifest["files"]
    files = {name: listed[name]["sha256"] for name in (*MODEL_FILES, *(m["image"] for m in metas))}
    return {"format": RECORD_FORMAT, "release": bundle.release, "bundle_id": bundle.id,
            "files": files, "platform": platform_info(label), "selftest": out,
            "map_crops": map_crops, "wall_s": round(time.monotonic() - t0, 3)}


def read_record(path: Path) -> dict:
    """A record written by `selftest --parity-record`."""
    path = Path(path)
    doc = read_json(path, "parity record")
    if not isinstance(doc, dict) or doc.get("format") != RECORD_FORMAT:
        raise UserError(f"{path} is not a parity record (format {RECORD_FORMAT}; write one "
                        f"with `proteus-edge selftest --bundle B --parity-record FILE`)")
    return doc


def _cosines(a: list, b: list) -> np.ndarray:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    na = np.maximum(np.linalg.norm(a, axis=-1), 1e-12)
    nb = np.maximum(np.linalg.norm(b, axis=-1), 1e-12)
    return (a * b).sum(-1) / (na * nb)


def _distance(r: dict, c: dict) -> float:
    """Metres between two records' positions of one frame; 0 where both are lost (no
    position), NaN where only one is."""
    if not (np.isfinite(r["x"]) or np.isfinite(c["x"])):
        return 0.0
    return float(np.hypot(r["x"] - c["x"], r["y"] - c["y"]))


def compare(reference: dict, current: dict) -> dict:
    """`current` (this machine's record) scored against `reference`; "passed" when every
    descriptor cosine is >= MIN_COSINE, every top-1 agrees and every position is within
    MAX_POSITION_DIFF_M."""
    ref_files, cur_files = reference.get("files", {}), current["files"]
    differ = sorted(k for k in cur_files if ref_files.get(k) != cur_files[k])
    if differ:
        raise UserError(f"the parity record is of another bundle ({', '.join(differ)} differ; "
                        f"the record's release {reference.get('bundle_id')}, this one "
                        f"{current['bundle_id']}): record it from the same bundle")
    rs, cs = reference["selftest"], current["selftest"]
    rm, cm = reference["map_crops"], current["map_crops"]
    if [f["image"] for f in rs] != [f["image"] for f in cs] or \
            [(c["image"], c["yaw"]) for c in rm] != [(c["image"], c["yaw"]) for c in cm]:
        raise UserError("the parity records list different frames or map crops")
    view_cos = np.concatenate([_cosines(r["descriptors"], c["descriptors"])
                               for r, c in zip(rs, cs)])
    crop_cos = _cosines([c["descriptor"] for c in rm], [c["descriptor"] for c in cm]) \
        if rm else np.ones(0)
    top1 = [r["reference_index"] == c["reference_index"] for r, c in zip(rs, cs)] + \
           [r["top1"] == c["top1"] for r, c in zip(rm, cm)]
    # informational: whether JPEG decoding and the crops gave the same bytes (then any
    # difference is the models' arithmetic)
    same_input = [r.get("input_sha256") == c.get("input_sha256") for r, c in zip(rs + rm, cs + cm)]
    pos = [_distance(r, c) for r, c in zip(rs, cs)]
    stage2 = [p for p, r, c in zip(pos, rs, cs) if r["stage2_ran"] and c["stage2_ran"]]
    cos_min = float(np.concatenate([view_cos, crop_cos]).min())      # NaN stays NaN
    pos_max = float(np.max(pos))
    problems = []
    if not cos_min >= MIN_COSINE:
        problems.append(f"descriptor cosine {cos_min:.6f} below {MIN_COSINE}")
    if not all(top1):
        problems.append(f"top-1 reference differs on {top1.count(False)} of {len(top1)}")
    if not pos_max <= MAX_POSITION_DIFF_M:
        problems.append(f"position differs by {pos_max * 100:.2f} cm (at most "
                        f"{MAX_POSITION_DIFF_M * 100:.0f} cm)")
    if [r["stage2_ran"] for r in rs] != [c["stage2_ran"] for c in cs]:
        problems.append("stage 2 ran on different frames")
    return {"passed": not problems, "problems": problems,
            "release": current["release"], "bundle_id": current["bundle_id"],
            "files": {k: current["files"][k] for k in MODEL_FILES},
            "descriptor_cos_min": cos_min, "selftest_cos_min": float(view_cos.min()),
            "map_crop_cos_min": float(crop_cos.min()) if len(crop_cos) else None,
            "descriptors": int(len(view_cos) + len(crop_cos)),
            "top1_agree": int(sum(top1)), "top1_total": len(top1),
            "inputs_identical": int(sum(same_input)),
            "position_diff_m_max": pos_max,
            "stage2_position_diff_m_max": float(np.max(stage2)) if stage2 else None,
            "thresholds": {"descriptor_cos_min": MIN_COSINE,
                           "position_diff_m_max": MAX_POSITION_DIFF_M},
            "reference_platform": reference["platform"], "platform": current["platform"],
            "record_s": current["wall_s"]}
