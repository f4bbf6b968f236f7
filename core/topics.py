"""Topic names of camera recordings (MCAP), shared by the simulator that writes them and the
edge runtime that replays them. A real robot's camera log uses the same names.

Timing: every message's log_time = publish_time = the capture time of its frame, in integer
nanoseconds; the three messages of one frame carry the same time.
"""

CAMERA_PANO = "/camera/pano"
"""foxglove.CompressedImage: the equirectangular 360° panorama (format "jpeg", frame_id
"camera", timestamp = capture time). Column 0 is azimuth -180°, the centre column the camera's
forward axis (calib.equirect conventions)."""

CAMERA_IMAGE = "/camera/image"
"""foxglove.CompressedImage: a perspective camera's image (for non-360° sources)."""

GROUND_TRUTH_POSE = "/ground_truth/pose"
"""foxglove.PoseInFrame, frame_id "ship": position x, y in metres with the deck's Y offset
applied (XHZ convention), z = camera height above its deck in metres; orientation = rotation
about +Z by the heading (the panorama's forward direction, CCW from ship +X)."""

GROUND_TRUTH_INFO = "/ground_truth/info"
"""JSON (jsonschema): {"deck": "L1", "scene": "011", "frame": 12, "heading_deg": 93.0} —
the XHZ scene and frame id this panorama is filed under."""

GROUND_TRUTH_INFO_SCHEMA = {
    "type": "object",
    "properties": {
        "deck": {"type": "string"},
        "scene": {"type": "string"},
        "frame": {"type": "integer"},
        "heading_deg": {"type": "number"},
    },
    "required": ["deck", "scene", "frame", "heading_deg"],
}

# What `proteus-edge run --log` writes.
EST_POSE = "/localization/pose"            # foxglove.PoseInFrame, frame "ship"
EST_DECK = "/localization/deck"            # JSON {"deck", "deck_index", "switched"}
EST_STATUS = "/localization/status"        # JSON status, confidence, latencies, reference
DIAGNOSTICS = "/diagnostics"               # JSON counters: dropped frames, decode failures, serial
SERIAL_LINK = "/serial/link"               # JSON serial link state changes
LOG_GROUND_TRUTH_POSE = GROUND_TRUTH_POSE  # carried through from a replay
LOG_GROUND_TRUTH_INFO = GROUND_TRUTH_INFO
THUMBNAIL = "/camera/thumbnail"            # foxglove.CompressedImage, low rate, optional

# The scene (core/scene.py), in the run log and in the simulator's recordings.
MAP_SCENE = "/map/scene"                   # foxglove.SceneUpdate: decks' plans, references, exits
MAP_FRAMES = "/tf"                         # foxglove.FrameTransforms: ship -> deck_<name>
EST_MARKER = "/localization/marker"        # foxglove.SceneUpdate: entity "estimate", status colour
GROUND_TRUTH_MARKER = "/ground_truth/marker"   # foxglove.SceneUpdate: entity "ground_truth"
