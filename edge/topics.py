"""Topic names read from recordings and written to the edge log.

Camera/ground-truth topics come from `proteus_edge.topics` (owned by sim/) once it exists; the
fallbacks below are the contract values and are used until then.
"""
from __future__ import annotations

try:  # the shared constants, when sim/ has landed them
    from proteus_edge import topics as _shared
except ImportError:  # pragma: no cover - before sim/ lands
    _shared = None

CAMERA_PANO = getattr(_shared, "CAMERA_PANO", "/camera/pano")
CAMERA_IMAGE = getattr(_shared, "CAMERA_IMAGE", "/camera/image")
GROUND_TRUTH_POSE = getattr(_shared, "GROUND_TRUTH_POSE", "/ground_truth/pose")
GROUND_TRUTH_INFO = getattr(_shared, "GROUND_TRUTH_INFO", "/ground_truth/info")

# What `proteus-edge run --log` writes.
EST_POSE = "/localization/pose"            # foxglove.PoseInFrame, frame "ship"
EST_DECK = "/localization/deck"            # JSON {"deck", "deck_index", "switched"}
EST_STATUS = "/localization/status"        # JSON status, confidence, latencies, reference
DIAGNOSTICS = "/diagnostics"               # JSON counters: dropped frames, decode failures, serial
SERIAL_LINK = "/serial/link"               # JSON serial link state changes
LOG_GROUND_TRUTH_POSE = "/ground_truth/pose"   # carried through from a replay
LOG_GROUND_TRUTH_INFO = "/ground_truth/info"
THUMBNAIL = "/camera/thumbnail"            # foxglove.CompressedImage, low rate, optional
