"""The two-stage localizer on ONNX Runtime, per the bundle contract (edge/README.md).

Per frame: query crop in the map's geometry (a panorama: the crop at the mount yaw, and one at
each further view offset of the manifest's `retrieval`, through the cached remap tables; a
perspective camera: its precomputed undistort-and-reproject tables) -> stage 1 (descriptor +
feature, one batched pass over the views) -> top-K cosine search (core/map_search.py: the bundle's
map index with an exact re-rank of its short list, or in a bundle without one a matrix-vector
product against the float32 map matrix; place descriptors of proteus_edge.core.views for a
panorama, the crop descriptors for a perspective camera's single view) -> the tracker
(core/tracker.py: deck with hysteresis and the deck-exit rule, the best reference on the held
deck, history kept honest) -> stage 2 with
the rolling two-frame history (features, *estimated* positions, azimuths) -> confidence and
status.

Stage-2 inputs, in the paper's order: reference 1 is the retrieved map crop, references 2 and 3
are the previous frame and the one before it:
    ref_features  [1,3,F] = [map feature, feature(t-1), feature(t-2)]
    ref_positions [1,3,2] = [map position, estimate(t-1), estimate(t-2)]   (normalized)
    azimuths      [1,4]   = [y_q, y_r1 (map crop yaw), y(t-1), y(t-2)]     (degrees)
Before the track holds two frames the output is the stage-1 (retrieved) position, 'coarse'; a
frame that disagrees with the track is at best 'coarse'. A frame whose stage-1 output or
similarities are not finite is 'lost' with no position (and restarts the track): a NaN ranks
anywhere, so its "nearest" map row would be arbitrary.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field, fields
from pathlib import Path

import cv2
import numpy as np
import onnxruntime as ort
import yaml
from threadpoolctl import threadpool_limits

from proteus_edge.calib.camera import load_calib, undistort_to_crop
from proteus_edge.calib.equirect import CropSpec, crop_maps
from proteus_edge.core.bundle import (STAGE1_INPUT, STAGE1_OUTPUTS, STAGE2_OUTPUT, STAGE2_OUTPUTS,
                                      Bundle, check_model_io)
from proteus_edge.core.policy import (OK_CONFIDENCE, confidence_model, cues, deck_told_apart,
                                      predict, sent_as_ok, stated_confidence, views_agree)
from proteus_edge.core.map_features import FeatureRows
from proteus_edge.core.map_search import CropIndexSearch, ExactSearch, IndexSearch, read_index
from proteus_edge.core import scene
from proteus_edge.core.tracker import Tracker, TrackerConfig
from proteus_edge.core.errors import UserError
from proteus_edge.core.ort_session import exact_int8_for, session_options
from proteus_edge.core.views import SINGLE, check_offsets, place_descriptors, query_place

log = logging.getLogger("proteus_edge.edge.localizer")

MAP_KEYS = ("descriptors", "features", "positions", "yaw", "deck", "source_ids")


def limit_blas_threads(n: int) -> None:
    """Pin numpy's BLAS (the retrieval matmul) and the map index's OpenMP to `n` threads. On a
    busy 2-core board a multi-threaded sgemv was measured 16x slower than one thread (14.8 vs
    0.9 ms for 6000x512)."""
    threadpool_limits(limits=n, user_api="blas")
    threadpool_limits(limits=n, user_api="openmp")


@dataclass
class LocalizerConfig:
    top_k: int = 5
    # the tracker's rules (core/tracker.py, where the defaults are explained)
    deck_switch_frames: int = TrackerConfig.deck_switch_frames
    gate_m: float = TrackerConfig.gate_m
    sim_slack: float = TrackerConfig.sim_slack
    reset_frames: int = TrackerConfig.reset_frames
    rerank: bool = TrackerConfig.rerank
    hold_deck: bool = TrackerConfig.hold_deck
    place_radius_m: float = TrackerConfig.place_radius_m
    margin_full: float = TrackerConfig.margin_full
    min_similarity: float = TrackerConfig.min_similarity
    lost_confidence: float = TrackerConfig.lost_confidence
    exit_radius_m: float = TrackerConfig.exit_radius_m
    established_frames: int = TrackerConfig.established_frames
    max_speed_mps: float = TrackerConfig.max_speed_mps
    frame_period_s: float = TrackerConfig.frame_period_s
    doubt_frames: int = TrackerConfig.doubt_frames
    doubt_confidence: float = TrackerConfig.doubt_confidence
    ref_gate_m: float = TrackerConfig.ref_gate_m
    ref_gate_frames: int = TrackerConfig.ref_gate_frames
    ref_gate_hold: bool = TrackerConfig.ref_gate_hold
    ok_confidence: float = OK_CONFIDENCE    # stage 2 ran but confidence below this: coarse
    # retrieve a panorama with its boresight crop alone, as a perspective camera does: one
    # stage-1 pass per frame instead of one per view, for a board that cannot afford the views
    # (the models were trained with them, so expect the single-crop figures or worse)
    single_view: bool = False
    # ONNX Runtime's exact int8 kernels: None asks for them on CPUs whose fast kernel saturates,
    # unless the bundle's weights are 7-bit (core/ort_session.py); True/False forces them, to
    # measure what they cost
    exact_int8: bool | None = None

    def tracker(self) -> TrackerConfig:
        return TrackerConfig(**{f.name: getattr(self, f.name) for f in fields(TrackerConfig)})


@dataclass
class Estimate:
    x: float                        # metres, ship frame
    y: float
    deck: str | None
    deck_index: int | None
    status: str                     # 'ok' | 'coarse' | 'lost'
    confidence: float
    reference_id: str               # the retrieved map crop (source id)
    reference_index: int
    similarity: float               # cosine of the query to that crop
    azimuth_deg: float              # the query's boresight azimuth
    coarse_x: float = math.nan      # the stage-1 position (retrieved crop)
    coarse_y: float = math.nan
    deck_switched: bool = False
    stage2_ran: bool = False
    views: int = 1                  # crops retrieved with (the panorama's views, or one)
    latency_ms: dict = field(default_factory=dict)


class Localizer:
    def __init__(self, bundle: Bundle, threads: int = 1, config: LocalizerConfig | None = None,
                 pano_yaw_deg: float | None = None):
        self.bundle = bundle
        self.config = config or LocalizerConfig()
        m = bundle.manifest
        self.spec0 = bundle.crop
        self.norm = bundle.coord_norm
        self.decks = bundle.decks
        calibration = m.get("calibration") or {}
        self.pano_yaw_deg = float(pano_yaw_deg if pano_yaw_deg is not None
                                  else calibration.get("panorama_mount_yaw_deg",
                                                       calibration.get("pano_yaw_deg", 0.0)))
        self.view_offsets = self._load_view_offsets()
        # the panorama's crops: the boresight first (its feature goes to stage 2), then the views
        self.pano_specs = [CropSpec((self.pano_yaw_deg + off) % 360.0, self.spec0.pitch_deg,
                                    self.spec0.hfov_deg, self.spec0.width, self.spec0.height)
                           for off in self.view_offsets]
        self.camera = self._load_camera()
        self._camera_crops: dict[tuple[int, int], object] = {}

        # --- ONNX Runtime sessions (one thread by default: the edge's one core)
        self.threads = max(1, int(threads))
        self.exact_int8 = exact_int8_for(m.get("quantization"), self.config.exact_int8)
        opts = session_options(self.threads, self.exact_int8)
        try:
            self.stage1 = ort.InferenceSession(str(bundle.file("stage1.onnx")), opts,
                                               providers=["CPUExecutionProvider"])
            self.stage2 = ort.InferenceSession(str(bundle.file("stage2.onnx")), opts,
                                               providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own Fail/InvalidGraph types
            raise UserError(f"bundle {bundle.path}: ONNX Runtime cannot load the models "
                            f"({str(exc).splitlines()[0]})") from None
        self._check_sessions()

        # --- the map: precomputed once, float32 normalized matrix for one matmul per frame
        self._load_map()
        limit_blas_threads(self.threads)

        # --- per-frame buffers, allocated once
        h, w = self.spec0.height, self.spec0.width
        self._crop = np.empty((h, w, 3), np.uint8)
        self._view_crops = [np.empty((h, w, 3), np.uint8) for _ in self.view_offsets[1:]]
        self._rgb = np.empty((h, w, 3), np.uint8)
        self._hwc = np.empty((h, w, 3), np.float32)
        self._input = np.empty((len(self.view_offsets), 3, h, w), np.float32)
        f = self.features.shape[1]
        self._qf = np.empty((1, f), np.float32)
        self._rf = np.empty((1, 3, f), np.float32)
        self._rp = np.empty((1, 3, 2), np.float32)
        self._az = np.empty((1, 4), np.float32)
        self.tracker = Tracker(self.positions, self.deck_index, self.config.tracker(),
                               self._load_deck_exits())
        self._last_t_ns: int | None = None
        self._warm_up()

    # ------------------------------------------------------------------ loading
    def _load_camera(self):
        path = self.bundle.file("calib.yaml")
        doc = yaml.safe_load(path.read_text()) if path.is_file() else None
        if not isinstance(doc, dict) or doc.get("camera") is None:
            return None      # a panorama-only bundle: no perspective camera to reproject
        try:
            return load_calib(path)[0]
        except UserError as exc:
            log.warning("calib.yaml unusable (%s): perspective sources will be refused", exc)
            return None

    def _load_view_offsets(self) -> tuple[int, ...]:
        """The manifest's retrieval views; a bundle without them retrieves with one crop."""
        got = (self.bundle.manifest.get("retrieval") or {}).get("view_offsets_deg", list(SINGLE))
        try:
            return check_offsets(got)
        except ValueError:
            raise UserError(f"bundle {self.bundle.path}: manifest retrieval.view_offsets_deg "
                            f"{got!r} must list degrees starting with 0, each once; re-export "
                            f"the bundle") from None

    def _check_sessions(self) -> None:
        where = f"bundle {self.bundle.path}"
        check_model_io(self.stage1, 1, f"{where}: stage1.onnx")
        shape = self.stage1.get_inputs()[0].shape
        want = [3, self.spec0.height, self.spec0.width]
        if len(shape) != 4 or any(isinstance(s, int) and s != v for s, v in zip(shape[1:], want)):
            raise UserError(f"{where}: stage1.onnx input shape {shape} does not take the "
                            f"manifest's crop [N, 3, {want[1]}, {want[2]}]")
        _, s2_out = check_model_io(self.stage2, 2, f"{where}: stage2.onnx")
        # p_init and the similarity weights, when the graph has them, feed the calibrated
        # confidence (manifest "confidence", fitted by model/confidence.py)
        self._stage2_outputs = [STAGE2_OUTPUT] + [n for n in STAGE2_OUTPUTS[1:] if n in s2_out]
        self._stage2_extra: dict = {}
        cal = self.bundle.manifest.get("confidence") \
            if {"p_init", "weights"} <= set(self._stage2_outputs) else None
        # a frame retrieved with the boresight crop alone (a perspective camera, single_view)
        # gets the model fitted on that retrieval, when the manifest has one
        self.calibrated = confidence_model(cal, several_views=True)
        self.calibrated_single = confidence_model(cal, several_views=False)

    def _map_file(self, name) -> Path:
        """A map file the manifest's `map` names: one the manifest lists (so verified)."""
        if not isinstance(name, str) or name not in self.bundle.manifest["files"]:
            raise UserError(f"bundle {self.bundle.path}: manifest map names {name!r}, which is "
                            f"not among its files; re-export the bundle")
        return self.bundle.file(name)

    def _load_map(self) -> None:
        """map.npz, and where the manifest's `map` names them (bundles exported with a map
        index), the stage-2 features as an uncompressed .npy read a row per frame
        (core/map_features.py) and the faiss index (core/map_search.py). Older bundles search
        exactly, in memory."""
        path = self.bundle.file("map.npz")
        info = self.bundle.manifest.get("map") or {}
        features_file, index_info = info.get("features_file"), info.get("index")
        keys = MAP_KEYS if features_file is None else [k for k in MAP_KEYS if k != "features"]
        try:
            data = np.load(path, allow_pickle=False)
            missing = [k for k in keys if k not in data.files]
            if missing:
                raise UserError(f"{path}: map lacks {missing}")
            raw = np.asarray(data["descriptors"])
            if features_file is None:
                feats = np.asarray(data["features"])
                if feats.dtype not in (np.float16, np.float32):
                    feats = feats.astype(np.float32)
            else:
                feats = FeatureRows(self._map_file(features_file))
            pos = np.asarray(data["positions"], np.float64)
            yaw = np.asarray(data["yaw"], np.float32)
            deck = np.asarray(data["deck"], np.int64)
            ids = [str(s) for s in data["source_ids"]]
            partners = np.asarray(data["view_partners"], np.int64) \
                if "view_partners" in data.files else None
        except (OSError, ValueError) as exc:
            raise UserError(f"{path}: cannot read the map ({exc})") from None
        m = len(raw)
        if m == 0 or raw.ndim != 2 or feats.ndim != 2 or feats.shape[0] != m or \
                pos.shape != (m, 2) or len(yaw) != m or len(deck) != m or len(ids) != m:
            raise UserError(f"{path}: map arrays disagree in length (descriptors {raw.shape}, "
                            f"features {feats.shape}, positions {pos.shape})")
        known = {d.index for d in self.decks.decks}
        unknown = sorted(set(np.unique(deck).tolist()) - known)
        if unknown:
            raise UserError(f"{path}: map deck index(es) {unknown} are not in the manifest's "
                            "deck table")
        if len(self.view_offsets) > 1 and (
                partners is None or partners.shape != (m, len(self.view_offsets)) or
                partners.min() < -1 or partners.max() >= m):
            raise UserError(f"{path}: view_partners must be [{m}, "
                            f"{len(self.view_offsets)}] map rows (or -1) for the "
                            f"manifest's views {list(self.view_offsets)}; re-export")
        self._raw_descriptors = raw
        self._sims = np.empty(m, np.float32)
        self._crop_search = None
        self.descriptors = self.places = None
        if index_info is None:
            # exact search, as bundles without an index always did
            self._crop_search = ExactSearch(self._unit_descriptors(), self._sims)
            self.descriptors = self._crop_search.matrix
            if len(self.view_offsets) > 1:
                self.places = np.ascontiguousarray(place_descriptors(raw, partners))
                self._place_search = ExactSearch(self.places, self._sims)
            else:
                self._place_search = self._crop_search
        else:
            self._place_search, self._crop_search = self._load_index(index_info, raw, partners)
        # Kept in the file's precision (float16 in exported maps: half the memory of the
        # largest array here); the one retrieved row per frame is widened into stage 2's input.
        self.features = feats if features_file is not None else np.ascontiguousarray(feats)
        self.positions = pos
        self.positions_norm = self.norm.normalize(pos).astype(np.float32)
        self.yaw = yaw
        self.deck_index = deck
        self.source_ids = ids
        self._deck_names = {d.index: d.name for d in self.decks.decks}
        # each deck's rows, for the held deck's best reference when the top-K has none
        self._deck_rows = {int(d): np.flatnonzero(deck == d) for d in np.unique(deck)}
        # and which rows lie on another deck, for the deck margin behind "ok"
        self._other_deck = {int(d): deck != d for d in np.unique(deck)}

    def _unit_descriptors(self) -> np.ndarray:
        desc = np.asarray(self._raw_descriptors, np.float32)
        norms = np.linalg.norm(desc, axis=1, keepdims=True)
        return np.ascontiguousarray(desc / np.maximum(norms, 1e-12))

    def _load_index(self, info: dict, raw: np.ndarray, partners) -> tuple:
        """(place search, one-crop search) through the map index. An index over the crops
        serves both; one over the place descriptors (bundles exported before) serves the place
        search, and one-crop frames search exactly (built on the first such frame)."""
        where = f"bundle {self.bundle.path}: manifest map.index"
        views = tuple(info.get("view_offsets_deg", ()))
        if views != self.view_offsets:
            raise UserError(f"{where} was built for the views {list(views)}, the manifest's "
                            f"retrieval uses {list(self.view_offsets)}; re-export the bundle")
        over = info.get("over", "places")
        if over not in ("crops", "places"):
            raise UserError(f"{where}.over is {over!r}: this runtime reads an index over "
                            f"'crops' or 'places'; update proteus-edge or re-export")
        path = self._map_file(info.get("file"))
        try:
            index = read_index(path)
        except RuntimeError as exc:
            raise UserError(f"{path}: cannot read the map index "
                            f"({str(exc).splitlines()[0]})") from None
        dim = raw.shape[1] * (1 if over == "crops" else len(views))
        if index.d != dim or index.ntotal != len(raw):
            raise UserError(f"{path}: the index holds {index.ntotal} rows of {index.d} values, "
                            f"the map {len(raw)} of {dim}; re-export the bundle")
        single = np.arange(len(raw), dtype=np.int32)[:, None]
        partners = single if partners is None else partners.astype(np.int32)
        args = (info["shortlist"], info.get("nprobe"), info.get("ef_search"))
        if over == "places":
            place = IndexSearch(index, raw, partners, *args)
            return place, (place if len(views) == 1 else None)
        crop = CropIndexSearch(index, raw, single, *args)
        return (crop if len(views) == 1 else CropIndexSearch(index, raw, partners, *args)), crop

    def _searcher(self, views: int):
        """The search for a query of `views` crops: the map's own (its index, when it has
        one; an index over the crops also serves one crop), or for one crop on a map of
        several views without such an index, exact search over the crop descriptors, built
        on the first such frame."""
        if views > 1:
            return self._place_search
        if self._crop_search is None:
            self.descriptors = self._unit_descriptors()
            self._crop_search = ExactSearch(self.descriptors, self._sims)
        return self._crop_search

    def _load_deck_exits(self) -> dict | None:
        """The manifest's deck exits ({deck name: [[x, y], ...]}) by deck index; None (no
        deck-exit rule) for a bundle exported without them."""
        exits = self.bundle.manifest.get("deck_exits")
        if exits is None:
            return None
        try:
            return {self.decks.by_name(name).index: np.asarray(points, np.float64).reshape(-1, 2)
                    for name, points in exits.items()}
        except (KeyError, ValueError, TypeError, AttributeError) as exc:
            raise UserError(f"bundle {self.bundle.path}: manifest deck_exits is unusable "
                            f"({exc}); re-export the bundle") from None

    def scene_plans(self) -> list:
        """The decks as the log's map scene draws them (core.scene): the map knows reference
        positions and deck exits, no walls, so each plan is the outline of the surveyed area."""
        return scene.plans_from_map(self.decks, self.positions, self.deck_index,
                                    self.bundle.manifest.get("deck_exits"))

    def _best_on_deck(self, search, deck: int) -> tuple:
        rows = self._deck_rows.get(int(deck))
        if rows is None or not len(rows):
            return None, None
        return search.best_in(rows)

    def _warm_up(self) -> None:
        """One stage-1 and one stage-2 pass: checks the output sizes against the map, and takes
        ONNX Runtime's first-run cost out of the first real frame."""
        self._input.fill(0.5)
        desc, feat = self.stage1.run(list(STAGE1_OUTPUTS), {STAGE1_INPUT: self._input[:1]})
        where = f"bundle {self.bundle.path}"
        if desc.shape != (1, self._raw_descriptors.shape[1]):
            raise UserError(f"{where}: stage1 descriptor is {list(desc.shape)}, the map's "
                            f"descriptors are [M, {self._raw_descriptors.shape[1]}]")
        if feat.shape != (1, self.features.shape[1]):
            raise UserError(f"{where}: stage1 feature is {list(feat.shape)}, the map's "
                            f"features are [M, {self.features.shape[1]}]")
        self._qf[:] = feat
        self._rf[:] = feat[:, None, :]
        self._rp.fill(0.0)
        self._az.fill(0.0)
        out = self._run_stage2()
        if out.shape != (1, 2):
            raise UserError(f"{where}: stage2 position is {list(out.shape)}, expected [N, 2]")

    # ------------------------------------------------------------------ per frame
    @property
    def history(self):
        return self.tracker.history

    def reset(self) -> None:
        self.tracker.reset()

    def deck_hint(self, deck_index: int | None) -> None:
        self.tracker.hint(deck_index)

    def make_query(self, frame) -> tuple[np.ndarray, float]:
        """The frame in the map's crop geometry (into a reused buffer) and its azimuth."""
        image = frame.image
        if frame.kind == "pano":
            self._cut_pano(image, self.pano_specs[0], self._crop)
            azimuth = self.pano_yaw_deg if frame.azimuth_deg is None else frame.azimuth_deg
            return self._crop, azimuth
        size = (image.shape[1], image.shape[0])
        crop_size = (self.spec0.width, self.spec0.height)
        if size == crop_size and (self.camera is None or
                                  (self.camera.width, self.camera.height) != crop_size):
            # already a map-style crop (dataset crops, the bundle's selftest frames)
            return image, 0.0 if frame.azimuth_deg is None else frame.azimuth_deg
        if self.camera is None:
            raise UserError("a perspective frame needs the camera calibration (calib.yaml in "
                            "the bundle) to be reprojected to the map's crop")
        cam_crop = self._camera_crops.get(size)
        if cam_crop is None:
            if size != (self.camera.width, self.camera.height):
                raise UserError(f"camera image is {size[0]}x{size[1]} but calib.yaml is for "
                                f"{self.camera.width}x{self.camera.height}")
            cam_crop = self._camera_crops[size] = undistort_to_crop(self.camera, self.spec0)
        cam_crop.apply(image, out=self._crop)
        azimuth = cam_crop.spec.yaw_deg if frame.azimuth_deg is None else frame.azimuth_deg
        return self._crop, azimuth

    @staticmethod
    def _cut_pano(image, spec: CropSpec, dst: np.ndarray) -> None:
        """One crop of a panorama into `dst`, through the remap tables cached per pano size."""
        h, w = image.shape[:2]
        map1, map2 = crop_maps(spec, w, h)
        cv2.remap(image, map1, map2, interpolation=cv2.INTER_LINEAR,
                  borderMode=cv2.BORDER_WRAP, dst=dst)

    def _pano_views(self, image) -> list[np.ndarray]:
        """The panorama's crops at the further view offsets (into reused buffers)."""
        for spec, dst in zip(self.pano_specs[1:], self._view_crops):
            self._cut_pano(image, spec, dst)
        return self._view_crops

    def _run_stage2(self) -> np.ndarray:
        outs = self.stage2.run(self._stage2_outputs, {"query_feature": self._qf,
                                                      "ref_features": self._rf,
                                                      "ref_positions": self._rp,
                                                      "azimuths": self._az})
        self._stage2_extra = dict(zip(self._stage2_outputs[1:], outs[1:]))
        return outs[0]

    def retrieve(self, desc: np.ndarray):
        """The map's best `top_k` for stage 1's view descriptors [V, D] (a place when V > 1):
        (rows, similarities, the search that found them), or None when the descriptors or a
        similarity are not finite (a NaN ranks anywhere)."""
        if not np.isfinite(desc).all():
            return None
        search = self._searcher(len(desc))
        if len(desc) > 1:
            q = query_place(desc)
        else:
            q = desc[0].astype(np.float32, copy=False)
            q = q / max(float(np.linalg.norm(q)), 1e-12)
        found = search.search(q, self.config.top_k)
        return None if found is None else (*found, search)

    def stage2_position(self, ref: int, feature: np.ndarray, azimuth: float,
                        history) -> np.ndarray:
        """Stage 2's normalized position for the query `feature` against map row `ref` and the
        track's two frames `history` [(feature, position m, azimuth), ...]."""
        self._qf[0] = feature
        self._rf[0, 0] = self.features[ref]
        self._rp[0, 0] = self.positions_norm[ref]
        self._az[0, 0] = azimuth
        self._az[0, 1] = self.yaw[ref]
        for slot, (h_feat, h_pos, h_az) in zip((1, 2), history):
            self._rf[0, slot] = h_feat
            self._rp[0, slot] = self.norm.normalize(h_pos)
            self._az[0, slot + 1] = h_az
        return self._run_stage2()[0]

    def stage1_input(self, frame) -> tuple[np.ndarray, float]:
        """The frame's stage-1 batch [V,3,H,W] (the query crop, then a panorama's further
        views; a reused buffer) and its azimuth."""
        crop, azimuth = self.make_query(frame)
        views = [crop]
        if frame.kind == "pano" and len(self.view_offsets) > 1 and not self.config.single_view:
            views += self._pano_views(frame.image)
        for n, view in enumerate(views):
            cv2.cvtColor(view, cv2.COLOR_BGR2RGB, dst=self._rgb)
            np.multiply(self._rgb, np.float32(1.0 / 255.0), out=self._hwc)
            self._input[n] = self._hwc.transpose(2, 0, 1)
        return self._input[:len(views)], azimuth

    def localize(self, frame) -> Estimate:
        cfg = self.config
        t0 = time.perf_counter()
        batch, azimuth = self.stage1_input(frame)
        views = range(len(batch))
        t1 = time.perf_counter()

        desc, feat = self.stage1.run(list(STAGE1_OUTPUTS), {STAGE1_INPUT: batch})
        t2 = time.perf_counter()

        found = self.retrieve(desc) if np.isfinite(feat).all() else None
        if found is None:
            return self._unusable(frame, azimuth, len(views), t0, t1, t2)
        top, top_sims, search = found
        t3 = time.perf_counter()

        # The tracker decides the deck, picks the reference (re-ranked by the track) and hands
        # out the history stage 2 may use (core/tracker.py).
        top, top_sims = self.tracker.with_held_deck(
            top, top_sims, lambda deck: self._best_on_deck(search, deck))
        sel = self.tracker.select(top, top_sims)
        deck, switched, ref = sel.deck, sel.deck_switched, sel.ref
        sim = float(top_sims[np.flatnonzero(top == ref)[0]])
        # the tracker's lost rule (no reference on the held deck, or another place clearly
        # better, or a weak match); the same rule runs in `proteus-edge eval`
        lost, confidence = self.tracker.lost(sel, top, top_sims)
        coarse = self.positions[ref]

        status = "coarse"
        position = coarse
        stage2_ms = None
        if lost:
            status = "lost"
        elif sel.history is not None:
            t_s2 = time.perf_counter()
            out = self.stage2_position(ref, feat[0], azimuth, sel.history)
            stage2_ms = (time.perf_counter() - t_s2) * 1e3
            if np.all(np.isfinite(out)):
                position = self.norm.denormalize(out.astype(np.float64))
                model = self.calibrated if len(views) > 1 else self.calibrated_single
                if model is not None:
                    confidence = self._calibrated_confidence(model, ref, top_sims, position,
                                                             sel.history)
                ok = sent_as_ok(sel.consistent, sel.deck_doubt, confidence, cfg.ok_confidence)
                # the searches behind the last two rules only where they decide: the other
                # decks' best place (the place query's search), then the view behind's own
                # search (a single crop has none), which replaces the place query
                if ok:
                    ok = self.deck_apart(search, ref, sim)
                if ok and len(views) > 1:
                    ok = self._views_agree(desc[1:], ref)
                status = "ok" if ok else "coarse"
        confidence = float(stated_confidence(confidence, sel.deck_doubt, cfg.doubt_confidence))
        t4 = time.perf_counter()

        # lost: the history must hold trusted estimates, so the track restarts; the frames'
        # own clock times the deck-exit rule's walk (a replay at any speed walks at its own)
        dt_s = None if self._last_t_ns is None else (frame.t_ns - self._last_t_ns) * 1e-9
        self._last_t_ns = frame.t_ns
        self.tracker.update(feat[0], position, azimuth, keep=status != "lost", dt_s=dt_s)
        return Estimate(
            x=float(position[0]), y=float(position[1]), deck=self._deck_names.get(deck),
            deck_index=deck, status=status, confidence=confidence,
            reference_id=self.source_ids[ref], reference_index=ref, similarity=sim,
            azimuth_deg=float(azimuth), coarse_x=float(coarse[0]), coarse_y=float(coarse[1]),
            deck_switched=switched, stage2_ran=stage2_ms is not None, views=len(views),
            latency_ms={"crop": (t1 - t0) * 1e3, "stage1": (t2 - t1) * 1e3,
                        "retrieval": (t3 - t2) * 1e3,
                        "stage2": stage2_ms if stage2_ms is not None else 0.0,
                        "decide": (t4 - t3) * 1e3 - (stage2_ms or 0.0),
                        "localize": (t4 - t0) * 1e3})

    def _unusable(self, frame, azimuth: float, views: int, t0: float, t1: float,
                  t2: float) -> Estimate:
        """The estimate of a frame stage 1 gave non-finite output for: lost, no position."""
        self._last_t_ns = frame.t_ns
        self.tracker.reset()
        deck = self.tracker.held_deck
        t3 = time.perf_counter()
        return Estimate(
            x=math.nan, y=math.nan, deck=self._deck_names.get(deck), deck_index=deck,
            status="lost", confidence=0.0, reference_id="", reference_index=-1,
            similarity=math.nan, azimuth_deg=float(azimuth), views=views,
            latency_ms={"crop": (t1 - t0) * 1e3, "stage1": (t2 - t1) * 1e3,
                        "retrieval": (t3 - t2) * 1e3, "stage2": 0.0, "decide": 0.0,
                        "localize": (t3 - t0) * 1e3})

    def deck_apart(self, search, ref: int, sim: float) -> bool:
        """core/policy.py's deck margin: the reference's similarity `sim` against the best
        map place of every other deck for the last query searched (through an index: the best
        on its short list, where any place as similar as the reference is)."""
        other = self._other_deck.get(int(self.deck_index[ref]))
        if other is None:
            return True
        _, best = search.best_where(other)
        return best is None or bool(deck_told_apart(sim, best))

    def _views_agree(self, view_desc: np.ndarray, ref: int) -> bool:
        """core/policy.py's views' agreement: each further view's own best map crop on the
        reference's deck, near it. Runs after the tracker is done with the place search (this
        overwrites its last query)."""
        rows = [self.view_top1(j, desc) for j, desc in enumerate(view_desc, start=1)]
        if None in rows:
            return False
        return bool(views_agree(self.positions[rows], self.deck_index[rows],
                                self.positions[ref], self.deck_index[ref]))

    def view_top1(self, view: int, desc: np.ndarray) -> int | None:
        """The map row whose crop at view `view` best matches `desc` (one view's descriptor),
        over all the map's crops, or None for a non-finite one."""
        return self._place_search.view_top1(view, desc, len(self.view_offsets))

    def _calibrated_confidence(self, m: dict, ref: int, top_sims: np.ndarray, position,
                               history) -> float:
        """P(error <= threshold) from the logistic model `m` (core/policy.py) on this frame's
        cues: its top-K similarities, the reference, the history, the estimate and stage 2's
        p_init and similarity weights."""
        hist = np.array([h[1] for h in history], np.float64)
        p_init = self.norm.denormalize(self._stage2_extra["p_init"][0].astype(np.float64))
        x = cues(top_sims[None], self.positions[ref][None], hist[None], position[None],
                 p_init[None], np.reshape(self._stage2_extra["weights"], (1, -1)))
        return float(predict(m, x)[0])
