"""Load and verify a bundle: the one thing the device trusts. Torch-free; export/ writes bundles,
deploy/ and the runtime verify them with this module.

    BUNDLE/manifest.json       format_version, contract, crop, coord_norm, decks, calibration,
                               files {name: {sha256, size}}, latency_budget_ms, producer, …
    BUNDLE/manifest.json.sig   optional: ed25519 signature over the exact manifest bytes (hex)
    BUNDLE/stage1.onnx, stage2.onnx, map.npz, calib.yaml
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

from proteus_edge.core.errors import UserError

FORMAT_VERSION = 1
MANIFEST = "manifest.json"
SIGNATURE = "manifest.json.sig"
REQUIRED_FILES = ("stage1.onnx", "stage2.onnx", "map.npz", "calib.yaml")


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def load_public_key(path: Path):
    """An ed25519 public key: PEM (as `proteus-edge keygen` writes) or 64 hex characters."""
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

    path = Path(path)
    if not path.is_file():
        raise UserError(f"public key {path} does not exist")
    data = path.read_bytes().strip()
    try:
        if data.startswith(b"-----BEGIN"):
            key = serialization.load_pem_public_key(data)
        else:
            key = Ed25519PublicKey.from_public_bytes(bytes.fromhex(data.decode()))
    except ValueError as exc:
        raise UserError(f"{path} is not an ed25519 public key ({exc})") from None
    if not isinstance(key, Ed25519PublicKey):
        raise UserError(f"{path} is not an ed25519 public key")
    return key


# The model IO contract the edge runtime speaks (docs/design.md, "Model IO").
STAGE1_INPUT = "image"                              # float32 [N,3,H,W] RGB 0..1
STAGE1_OUTPUTS = ("descriptor", "feature")          # [N,D] L2-normalized, [N,F]
STAGE2_INPUTS = ("query_feature", "ref_features", "ref_positions", "azimuths")
STAGE2_OUTPUT = "position"                          # [N,2] normalized


def _names(entry) -> list[str]:
    """Names from a contract entry: {"name": spec, …}, [{"name": …}, …], ["name", …] or "name"."""
    if isinstance(entry, dict):
        return list(entry)
    if isinstance(entry, str):
        return [entry]
    if isinstance(entry, list):
        return [e["name"] if isinstance(e, dict) and "name" in e else str(e) for e in entry]
    return []


def check_contract(manifest: dict, where="manifest.json") -> None:
    """The manifest's contract, crop and normalization are what this runtime speaks; anything
    else is refused with one line saying which name or field differs."""
    contract = manifest.get("contract")
    if not isinstance(contract, dict) or not isinstance(contract.get("stage1"), dict) \
            or not isinstance(contract.get("stage2"), dict):
        raise UserError(f"{where}: contract must have 'stage1' and 'stage2' entries")
    s1, s2 = contract["stage1"], contract["stage2"]
    inputs = _names(s1.get("input", s1.get("inputs")))
    if inputs != [STAGE1_INPUT]:
        raise UserError(f"{where}: stage-1 contract input is {inputs}, this runtime feeds "
                        f"[{STAGE1_INPUT!r}] (float32 [N,3,H,W] RGB 0..1)")
    missing = [n for n in STAGE1_OUTPUTS if n not in _names(s1.get("outputs"))]
    if missing:
        raise UserError(f"{where}: stage-1 contract lacks output(s) {missing} "
                        f"(needs {list(STAGE1_OUTPUTS)})")
    inputs2 = _names(s2.get("inputs"))
    if sorted(inputs2) != sorted(STAGE2_INPUTS):
        raise UserError(f"{where}: stage-2 contract inputs are {inputs2}, this runtime feeds "
                        f"{list(STAGE2_INPUTS)}")
    if STAGE2_OUTPUT not in _names(s2.get("output", s2.get("outputs"))):
        raise UserError(f"{where}: stage-2 contract has no {STAGE2_OUTPUT!r} output")
    crop = manifest.get("crop")
    try:
        ok = float(crop["hfov_deg"]) > 0 and int(crop["width"]) > 0 and int(crop["height"]) > 0
    except (KeyError, TypeError, ValueError):
        ok = False
    if not ok:
        raise UserError(f"{where}: crop must give positive hfov_deg, width and height")
    norm = manifest.get("coord_norm")
    try:
        ok = len(norm["min"]) == 2 and float(norm["scale"]) > 0
    except (KeyError, TypeError, ValueError):
        ok = False
    if not ok:
        raise UserError(f"{where}: coord_norm must be {{min: [x, y], scale > 0}}")


@dataclass(frozen=True)
class Bundle:
    path: Path
    manifest: dict
    id: str              # sha256 of the manifest bytes, first 16 hex digits
    signed: bool         # a signature file is present
    signature_verified: bool

    def file(self, name: str) -> Path:
        return self.path / name

    @property
    def crop(self):
        from proteus_edge.calib.equirect import CropSpec

        c = self.manifest["crop"]
        return CropSpec(0.0, 0.0, float(c["hfov_deg"]), int(c["width"]), int(c["height"]))

    @property
    def coord_norm(self):
        from proteus_edge.core.ship import CoordNorm

        return CoordNorm.from_dict(self.manifest["coord_norm"])

    @property
    def decks(self):
        from proteus_edge.core.ship import DeckTable

        return DeckTable.from_dict(self.manifest["decks"])


def load_bundle(path, key: Path | None = None, contract: bool = False) -> Bundle:
    """Verify every file's sha256 and size, the format version, and the signature when a key is
    given; with `contract=True` (the runtime) also the model IO contract, crop and coordinate
    normalization (`check_contract`). Any problem is one UserError line naming the file;
    nothing is half-loaded."""
    path = Path(path)
    if not path.is_dir():
        raise UserError(f"bundle {path} does not exist or is not a directory "
                        f"(build one with `proteus-edge export`, or `make demo`)")
    manifest_path = path / MANIFEST
    if not manifest_path.is_file():
        raise UserError(f"{path} has no {MANIFEST}: not a proteus-edge bundle")
    raw = manifest_path.read_bytes()
    try:
        manifest = json.loads(raw)
    except json.JSONDecodeError as exc:
        raise UserError(f"{manifest_path}: not valid JSON ({exc})") from None
    version = manifest.get("format_version") if isinstance(manifest, dict) else None
    if version != FORMAT_VERSION:
        raise UserError(f"{manifest_path}: unknown bundle format version {version!r} (this "
                        f"proteus-edge reads version {FORMAT_VERSION}); upgrade proteus-edge or "
                        f"re-export the bundle")
    files = manifest.get("files")
    if not isinstance(files, dict):
        raise UserError(f"{manifest_path}: no 'files' table")
    for name in REQUIRED_FILES:
        if name not in files:
            raise UserError(f"{manifest_path}: required file {name} is not listed")
    for name, entry in sorted(files.items()):
        f = path / name
        if Path(name).is_absolute() or ".." in Path(name).parts:
            raise UserError(f"{manifest_path}: unsafe file name {name!r}")
        if not f.is_file():
            raise UserError(f"{f} is missing (listed in {MANIFEST})")
        if f.stat().st_size != entry.get("size"):
            raise UserError(f"{f}: size {f.stat().st_size} differs from the manifest's "
                            f"{entry.get('size')} (file changed or truncated)")
        if sha256_file(f) != entry.get("sha256"):
            raise UserError(f"{f}: sha256 differs from the manifest (file changed after export)")
    for key_name in ("contract", "crop", "coord_norm", "decks"):
        if key_name not in manifest:
            raise UserError(f"{manifest_path}: missing {key_name!r}")
    if contract:
        check_contract(manifest, manifest_path)
    sig_path = path / SIGNATURE
    signed, verified = sig_path.is_file(), False
    if key is not None:
        if not signed:
            raise UserError(f"{path} is not signed, but a key was given ({key})")
        from cryptography.exceptions import InvalidSignature

        public = load_public_key(key)
        try:
            public.verify(bytes.fromhex(sig_path.read_text().strip()), raw)
        except (InvalidSignature, ValueError):
            raise UserError(f"{sig_path}: signature does not match {key} "
                            f"(bundle altered, or signed with another key)") from None
        verified = True
    return Bundle(path, manifest, hashlib.sha256(raw).hexdigest()[:16], signed, verified)
