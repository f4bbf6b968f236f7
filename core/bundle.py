"""The bundle: the one thing the device trusts. Its format, contract, manifest schema, id,
writing, signing, packing, the tar reader and the verification all live here. Torch-free: the
robot runs this module (`flash`, `selftest`, `run`), the export writes with it.

    BUNDLE/manifest.json       format_version, contract, crop, coord_norm, decks, calibration,
                               files {name: {sha256, size}}, latency_budget_ms, producer, …
                               (MANIFEST_SCHEMA)
    BUNDLE/manifest.json.sig   ed25519 signature over the exact manifest bytes (hex)
    BUNDLE/stage1.onnx, stage2.onnx, map.npz, calib.yaml, selftest/*.jpg
    BUNDLE/map_features.npy, map_index.faiss   (optional, named by manifest `map`: the stage-2
                               features the edge reads a row per frame, the retrieval index; a
                               bundle without them keeps the features in map.npz and searches
                               exactly)

Trust: whatever installs or runs a bundle (`flash`, `selftest`, `run`, `service`) passes
`trust` to load_bundle: a TrustStore (`<root>/etc/proteus-edge/trusted/*.pub`) or one public
key file (`--key`, which replaces the store for that command). The signature must verify
against one of those keys; a signature that does not is always refused; an unsigned bundle
passes only with `allow_unsigned` (and the Bundle says so, for the reports); no trusted key at
all refuses every bundle with the line that says how to add one. `trust=None` checks the
files alone, for tools that only inspect a bundle (`bundle info`, benchmarks).

The rules a bundle obeys, a directory or a .tar alike (`bundle verify`, `flash`, the runtime):
plain files and folders only (a symbolic link, hard link, device or fifo is refused, never
followed or copied); every file is listed in the manifest with its sha256 and size, except the
manifest and its signature, which sit at the top and nowhere else. A tar's member names are
relative, without `..`, each once; a tar whose members all sit in one top-level folder holding
manifest.json is read as that folder (the folder is stripped).
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import stat
import tarfile
import tempfile
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Iterator

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey
from jsonschema import Draft202012Validator, validators
from jsonschema.exceptions import best_match

from proteus_edge.core.crop import CropSpec
from proteus_edge.core.errors import UserError
from proteus_edge.core.ship import CoordNorm, DeckTable

FORMAT_VERSION = 1
MANIFEST = "manifest.json"
SIGNATURE = "manifest.json.sig"
REQUIRED_FILES = ("stage1.onnx", "stage2.onnx", "map.npz", "calib.yaml")
MAP_FEATURES_FILE = "map_features.npy"
MAP_INDEX_FILE = "map_index.faiss"

# The model IO contract the edge runtime speaks (docs/design.md, "Contracts").
STAGE1_INPUT = "image"                              # float32 [N,3,H,W] RGB 0..1
STAGE1_OUTPUTS = ("descriptor", "feature")          # [N,D] L2-normalized, [N,F]
STAGE2_INPUTS = ("query_feature", "ref_features", "ref_positions", "azimuths")
# position [N,2] normalized (required); p_init [N,2] and the similarity weights [N,3] feed the
# calibrated confidence when the graph has them
STAGE2_OUTPUTS = ("position", "p_init", "weights")
STAGE2_OUTPUT = STAGE2_OUTPUTS[0]

# A robot's trusted public keys, under its root (`/` on the robot, --root in tests).
TRUST_DIR = PurePosixPath("etc/proteus-edge/trusted")
DEFAULT_TRUST_DIR = Path("/") / TRUST_DIR


# ------------------------------------------------------------------ the manifest schema
def _finite(checker, instance) -> bool:
    return (isinstance(instance, (int, float)) and not isinstance(instance, bool)
            and math.isfinite(instance))


# "number" is a finite number: NaN passes every numeric bound, so it must not be a number here.
_Validator = validators.extend(
    Draft202012Validator,
    type_checker=Draft202012Validator.TYPE_CHECKER.redefine("number", _finite))

_NUM = {"type": "number"}
_POSITIVE = {"type": "number", "exclusiveMinimum": 0}
_XY = {"type": "array", "items": _NUM, "minItems": 2, "maxItems": 2}
_OBJECT = {"type": "object"}
_OPTIONAL_OBJECT = {"type": ["object", "null"]}

# What export/main.py writes; fields it adds later are allowed (additionalProperties).
MANIFEST_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "type": "object",
    "required": ["format_version", "files", "contract", "crop", "coord_norm", "decks"],
    "properties": {
        "format_version": {"const": FORMAT_VERSION},
        # grows with every export; a robot refuses a release lower than one it has run.
        # Bundles exported before the field count as release 0.
        "release": {"type": "integer", "minimum": 0},
        "files": {
            "type": "object",
            "required": list(REQUIRED_FILES),
            "additionalProperties": {
                "type": "object", "required": ["sha256", "size"],
                "properties": {"sha256": {"type": "string", "pattern": "^[0-9a-f]{64}$"},
                               "size": {"type": "integer", "minimum": 0}}}},
        "contract": {
            "type": "object", "required": ["stage1", "stage2"],
            "properties": {"stage1": _OBJECT, "stage2": _OBJECT}},
        "crop": {
            "type": "object", "required": ["hfov_deg", "width", "height"],
            "properties": {"hfov_deg": {"type": "number", "exclusiveMinimum": 0, "maximum": 180},
                           "width": {"type": "integer", "minimum": 1},
                           "height": {"type": "integer", "minimum": 1}}},
        "coord_norm": {
            "type": "object", "required": ["min", "scale"],
            "properties": {"min": _XY, "scale": _POSITIVE}},
        "decks": {
            "type": "array",
            "items": {"type": "object", "required": ["name", "index", "y_offset", "scenes"],
                      "properties": {"name": {"type": "string"}, "index": {"type": "integer"},
                                     "y_offset": _NUM,
                                     "scenes": {"type": "array", "items": {"type": "string"}}}}},
        "deck_exits": {"type": "object", "additionalProperties": {"type": "array", "items": _XY}},
        "calibration": {
            "type": "object",
            "properties": {"panorama_mount_yaw_deg": _NUM, "pano_yaw_deg": _NUM,
                           "camera": {"type": "boolean"}}},
        "retrieval": {
            "type": "object",
            "properties": {"view_offsets_deg": {"type": "array", "items": {"type": "integer"},
                                                "minItems": 1}}},
        "map": {
            "type": "object",
            "properties": {
                "features_file": {"type": "string"},
                "index": {
                    "type": "object",
                    "required": ["file", "factory", "shortlist", "view_offsets_deg"],
                    "properties": {"file": {"type": "string"}, "factory": {"type": "string"},
                                   "nprobe": {"type": "integer", "minimum": 1},
                                   "ef_search": {"type": "integer", "minimum": 1},
                                   "shortlist": {"type": "integer", "minimum": 1},
                                   "view_offsets_deg": {"type": "array",
                                                        "items": {"type": "integer"},
                                                        "minItems": 1}}}}},
        "precision": {"enum": ["int8", "fp16", "fp32"]},
        "stage2_precision": {"enum": ["int8", "fp16", "fp32"]},
        "latency_budget_ms": _POSITIVE,
        "latency_target_ms": _POSITIVE,
        "selftest": {
            "type": "array",
            "items": {"type": "object",
                      "required": ["image", "x", "y", "deck", "azimuth_deg", "t_ms"],
                      "properties": {"image": {"type": "string"},
                                     "kind": {"enum": ["pano", "crop"]},
                                     "x": _NUM, "y": _NUM, "deck": {"type": "string"},
                                     "azimuth_deg": _NUM, "t_ms": {"type": "integer"}}}},
        "confidence": _OPTIONAL_OBJECT,
        "quantization": _OPTIONAL_OBJECT,
        "parity": _OBJECT,
        # the bundle run on other machines against the one that exported it (deploy/parity.py),
        # added by `proteus-edge bundle add-parity`; bundles without it load as before
        "platform_parity": {
            "type": "array",
            "items": {"type": "object",
                      "required": ["machine", "passed", "descriptor_cos_min", "top1_agree",
                                   "top1_total", "position_diff_m_max", "reference_machine"],
                      "properties": {"machine": {"type": "string"},
                                     "label": {"type": ["string", "null"]},
                                     "passed": {"type": "boolean"},
                                     "descriptor_cos_min": _NUM,
                                     "top1_agree": {"type": "integer", "minimum": 0},
                                     "top1_total": {"type": "integer", "minimum": 0},
                                     "position_diff_m_max": {"type": "number", "minimum": 0},
                                     "reference_machine": {"type": "string"}}}},
        "models": _OBJECT,
        "producer": _OBJECT,
    },
}
_VALIDATOR = _Validator(MANIFEST_SCHEMA)


def _field(path) -> str:
    """A JSON path as one reads it: crop.hfov_deg, files['map.npz'].size, selftest[0].x."""
    out = ""
    for part in path:
        if isinstance(part, int):
            out += f"[{part}]"
        elif part.isidentifier():
            out += f".{part}" if out else part
        else:
            out += f"[{part!r}]"
    return out


def parse_manifest(raw: bytes, where) -> dict:
    """The manifest's bytes as a dict that follows MANIFEST_SCHEMA, or one UserError line
    naming `where` and the field."""
    try:
        manifest = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise UserError(f"{where}: not valid JSON ({exc})") from None
    version = manifest.get("format_version") if isinstance(manifest, dict) else None
    if version != FORMAT_VERSION or isinstance(version, bool):
        raise UserError(f"{where}: unknown bundle format version {version!r} (this "
                        f"proteus-edge reads version {FORMAT_VERSION}); upgrade proteus-edge or "
                        f"re-export the bundle")
    error = best_match(_VALIDATOR.iter_errors(manifest))
    if error is not None:
        field = _field(error.absolute_path)
        message = " ".join(error.message.split())
        if len(message) > 200:
            message = message[:200] + " …"
        raise UserError(f"{where}: {field + ': ' if field else ''}{message}")
    for name in manifest["files"]:
        p = PurePosixPath(name)
        if p.is_absolute() or ".." in p.parts or p.as_posix() != name or "\\" in name:
            raise UserError(f"{where}: unsafe file name {name!r} in files")
        if p.name in (MANIFEST, SIGNATURE):
            raise UserError(f"{where}: files lists {name!r}; a bundle has one {MANIFEST}, at "
                            f"its top, never listed")
    return manifest


# ------------------------------------------------------------------ the model IO contract
def _names(entry) -> list[str]:
    """Names from a contract entry: {"name": spec, …}, [{"name": …}, …], ["name", …] or "name"."""
    if isinstance(entry, dict):
        return list(entry)
    if isinstance(entry, str):
        return [entry]
    if isinstance(entry, list):
        return [e["name"] if isinstance(e, dict) and "name" in e else str(e) for e in entry]
    return []


def _check_names(stage: int, inputs: list[str], outputs: list[str], where) -> None:
    """One rule for the names, whether they come from a manifest or from a model."""
    if stage == 1:
        if inputs != [STAGE1_INPUT]:
            raise UserError(f"{where}: inputs are {inputs}, the stage-1 contract needs exactly "
                            f"one input named {STAGE1_INPUT!r} (float32 [N,3,H,W] RGB 0..1)")
        need = {"descriptor": "[N,D], L2-normalized", "feature": "[N,F]"}
    else:
        if sorted(inputs) != sorted(STAGE2_INPUTS):
            raise UserError(f"{where}: inputs are {inputs}, the stage-2 contract needs "
                            f"{list(STAGE2_INPUTS)}")
        need = {STAGE2_OUTPUT: "[N,2], normalized"}
    for name, shape in need.items():
        if name not in outputs:
            raise UserError(f"{where}: no output named {name!r} (outputs: {outputs}); the "
                            f"stage-{stage} contract needs {name!r} {shape}")


def check_contract(manifest: dict, where=MANIFEST) -> None:
    """The manifest's model contract names what this runtime speaks (the schema has checked
    the crop and normalization); anything else is one line saying which name differs."""
    for stage in (1, 2):
        s = manifest["contract"][f"stage{stage}"]
        _check_names(stage, _names(s.get("inputs", s.get("input"))),
                     _names(s.get("outputs", s.get("output"))), f"{where}: contract.stage{stage}")


def check_model_io(model, stage: int, where) -> tuple[list[str], list[str]]:
    """An ONNX Runtime session's (or an ONNX ModelProto's) input and output names against the
    stage-1 or stage-2 contract; returns (inputs, outputs). One line naming `where` otherwise."""
    if hasattr(model, "get_inputs"):
        inputs = [i.name for i in model.get_inputs()]
        outputs = [o.name for o in model.get_outputs()]
    else:
        graph = getattr(model, "graph", model)
        weights = {i.name for i in graph.initializer}
        inputs = [i.name for i in graph.input if i.name not in weights]
        outputs = [o.name for o in graph.output]
    _check_names(stage, inputs, outputs, where)
    return inputs, outputs


# ------------------------------------------------------------------ files and ids
def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def bundle_id(manifest_bytes: bytes) -> str:
    """The release id: sha256 of the exact manifest bytes (which list every file's sha256),
    first 16 hex digits."""
    return hashlib.sha256(manifest_bytes).hexdigest()[:16]


def fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_synced(src, target: Path) -> None:
    """Stream `src` into a new file (never through an existing name or link), fsynced."""
    fd = os.open(target, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o644)
    with os.fdopen(fd, "wb") as fo:
        shutil.copyfileobj(src, fo, 1 << 20)
        fo.flush()
        os.fsync(fo.fileno())


def _entries(root: Path, shown: Path) -> Iterator[tuple[PurePosixPath, bool]]:
    """(relative path, is a folder) for everything under root, parents first; a symbolic link
    or anything but a plain file or folder is refused, never followed."""
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames.sort()
        for name in sorted(dirnames + filenames):
            p = Path(dirpath, name)
            rel = PurePosixPath(p.relative_to(root).as_posix())
            mode = os.lstat(p).st_mode
            if stat.S_ISLNK(mode):
                raise UserError(f"{shown / rel} is a symbolic link; a bundle holds plain files "
                                f"and folders only")
            if not (stat.S_ISREG(mode) or stat.S_ISDIR(mode)):
                raise UserError(f"{shown / rel} is not a plain file; a bundle holds plain files "
                                f"and folders only")
            yield rel, stat.S_ISDIR(mode)


# ------------------------------------------------------------------ reading and verifying
@dataclass(frozen=True)
class Bundle:
    path: Path           # the resolved, verified release: every file() reads from here
    manifest: dict
    id: str              # bundle_id(manifest bytes)
    signed: bool         # a signature file is present
    signature_verified: bool
    trusted_key: "TrustedKey | None" = None   # the key the signature verified with
    trusted_by: str | None = None     # where that key came from: the store or --key
    unsigned_allowed: bool = False    # unsigned, accepted because allow_unsigned was given

    def file(self, name: str) -> Path:
        return self.path / name

    @property
    def release(self) -> int:
        """The manifest's release number (0 for a bundle exported before it existed)."""
        return int(self.manifest.get("release", 0))

    @property
    def trust(self) -> dict:
        """How this bundle was trusted, as the reports and the run log record it."""
        key = self.trusted_key
        return {"signed": self.signed, "signature_verified": self.signature_verified,
                "key": key.name if key else None, "fingerprint": key.fingerprint if key else None,
                "trusted_by": self.trusted_by, "allow_unsigned": self.unsigned_allowed}

    @property
    def crop(self) -> CropSpec:
        c = self.manifest["crop"]
        return CropSpec(0.0, 0.0, float(c["hfov_deg"]), int(c["width"]), int(c["height"]))

    @property
    def coord_norm(self) -> CoordNorm:
        return CoordNorm.from_dict(self.manifest["coord_norm"])

    @property
    def decks(self) -> DeckTable:
        return DeckTable.from_dict(self.manifest["decks"])


def load_bundle(path, trust: "TrustStore | str | Path | None" = None,
                allow_unsigned: bool = False, contract: bool = False) -> Bundle:
    """Verify a bundle directory: the manifest against MANIFEST_SCHEMA, nothing in the folder
    but plain files the manifest lists (and the manifest and its signature), every file's
    sha256 and size, and the signature against `trust` (a TrustStore, or one public key file:
    see the module's docstring); with `contract=True` (the runtime) also the model IO contract
    names. The path is resolved once (a `current` symlink to its release) and the Bundle reads
    only from there, so a switch of the link after the check cannot mix releases. Any problem
    is one UserError line naming the file."""
    shown = Path(path)
    if not shown.is_dir():
        raise UserError(f"bundle {shown} does not exist or is not a directory "
                        f"(build one with `proteus-edge export`, or `make demo`)")
    root = shown.resolve()
    entries = list(_entries(root, shown))
    if (PurePosixPath(MANIFEST), False) not in entries:
        raise UserError(f"{shown} has no {MANIFEST}: not a proteus-edge bundle")
    raw = (root / MANIFEST).read_bytes()
    manifest = parse_manifest(raw, shown / MANIFEST)
    files = manifest["files"]
    for rel, is_dir in entries:
        name = rel.as_posix()
        if not is_dir and name not in files and name not in (MANIFEST, SIGNATURE):
            raise UserError(f"{shown / name} is not listed in {MANIFEST} (added after export?); "
                            f"a bundle holds only the files its manifest lists")
    for name, entry in sorted(files.items()):
        f, where = root / name, shown / name
        try:
            st = os.lstat(f)
        except (FileNotFoundError, NotADirectoryError):
            raise UserError(f"{where} is missing (listed in {MANIFEST})") from None
        if not stat.S_ISREG(st.st_mode):
            raise UserError(f"{where} is not a plain file (listed in {MANIFEST})")
        if st.st_size != entry["size"]:
            raise UserError(f"{where}: size {st.st_size} differs from the manifest's "
                            f"{entry['size']} (file changed or truncated)")
        if sha256_file(f) != entry["sha256"]:
            raise UserError(f"{where}: sha256 differs from the manifest (file changed after export)")
    if contract:
        check_contract(manifest, shown / MANIFEST)
    sig_path = root / SIGNATURE
    signed = sig_path.is_file()
    if trust is None:
        return Bundle(root, manifest, bundle_id(raw), signed, False)
    store = trust if isinstance(trust, TrustStore) else None
    keys = store.keys() if store else [TrustedKey.read(Path(trust))]
    source = f"trust store {store.directory}" if store else f"--key {trust}"
    if not signed and allow_unsigned:
        return Bundle(root, manifest, bundle_id(raw), False, False, trusted_by=source,
                      unsigned_allowed=True)
    if not keys:
        raise UserError(store.empty_message())
    if not signed:
        raise UserError(f"{shown} is not signed; this robot runs only bundles signed with a "
                        f"key it trusts (export --sign KEY), or an unsigned one with "
                        f"--allow-unsigned")
    try:
        signature = bytes.fromhex(sig_path.read_text().strip())
    except (ValueError, UnicodeDecodeError):
        raise UserError(f"{shown / SIGNATURE} is not a hex ed25519 signature") from None
    for key in keys:
        try:
            key.public.verify(signature, raw)
        except InvalidSignature:
            continue
        return Bundle(root, manifest, bundle_id(raw), True, True, trusted_key=key,
                      trusted_by=source)
    names = ", ".join(f"{k.name} {k.fingerprint}" for k in keys)
    raise UserError(f"{shown / SIGNATURE}: signature does not match "
                    f"{'the key' if store is None else 'any trusted key'} ({names}; {source}): "
                    f"bundle altered, or signed with a key this robot does not trust")


# ------------------------------------------------------------------ trusted keys
def key_fingerprint(key: Ed25519PublicKey) -> str:
    """sha256 of the raw 32-byte public key, the first 16 hex digits."""
    raw = key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return hashlib.sha256(raw).hexdigest()[:16]


@dataclass(frozen=True)
class TrustedKey:
    name: str            # the file's name without .pub
    fingerprint: str
    path: Path
    public: Ed25519PublicKey

    @classmethod
    def read(cls, path: Path) -> "TrustedKey":
        public = load_public_key(path)
        name = path.name[:-4] if path.name.endswith(".pub") else path.name
        return cls(name, key_fingerprint(public), path, public)


class TrustStore:
    """The public keys a robot trusts: every `*.pub` in one folder (`<root>/etc/proteus-edge/
    trusted`, written by `proteus-edge trust add`). A missing folder trusts nothing; a file
    there that is not an ed25519 public key is an error, never skipped."""

    def __init__(self, directory):
        self.directory = Path(directory)

    @classmethod
    def under(cls, root) -> "TrustStore":
        return cls(Path(root) / TRUST_DIR)

    def keys(self) -> list[TrustedKey]:
        if not self.directory.is_dir():
            return []
        keys = []
        for path in sorted(self.directory.glob("*.pub")):
            try:
                keys.append(TrustedKey.read(path))
            except UserError as exc:
                raise UserError(f"trust store: {exc}; remove it (`proteus-edge trust remove "
                                f"{path.name[:-4]}`)") from None
        return keys

    def empty_message(self) -> str:
        d = self.directory
        root = d.parents[len(TRUST_DIR.parts) - 1] if d.as_posix().endswith(
            TRUST_DIR.as_posix()) else None
        where = f"--root {root}" if root is not None else "--root …"
        return (f"no trusted key in {d}: this robot refuses every bundle until the fleet's "
                f"public key is added (`proteus-edge trust add fleet.pub {where}`)")


def trust_source(trust_dir=None, key=None) -> "TrustStore | Path":
    """What a command trusts: `--key PUB` alone when given, else the store in `trust_dir`
    (default /etc/proteus-edge/trusted)."""
    if key is not None:
        return Path(key)
    return TrustStore(DEFAULT_TRUST_DIR if trust_dir is None else trust_dir)


# ------------------------------------------------------------------ the tar reader
def _kind(m: tarfile.TarInfo) -> str:
    if m.issym():
        return "a symbolic link"
    if m.islnk():
        return "a hard link"
    if m.ischr() or m.isblk():
        return "a device file"
    if m.isfifo():
        return "a fifo"
    return "not a plain file"


def _tar_plan(source: Path, members: list[tarfile.TarInfo]
              ) -> list[tuple[tarfile.TarInfo, PurePosixPath]]:
    """Each member and where it lands in the bundle, under the bundle rules."""
    plan, seen = [], set()
    for m in members:
        rel = PurePosixPath(m.name)
        if rel.is_absolute():
            raise UserError(f"{source}: member {m.name} is an absolute path; a bundle's paths "
                            f"are relative")
        if ".." in rel.parts:
            raise UserError(f"{source}: member {m.name} climbs out of the bundle ('..')")
        if not (m.isfile() or m.isdir()):
            raise UserError(f"{source}: member {m.name} is {_kind(m)}; a bundle holds plain "
                            f"files and folders only")
        if rel in seen:
            raise UserError(f"{source}: member {m.name} appears twice")
        seen.add(rel)
        plan.append((m, rel))
    # One rule for a top-level folder: members all under one folder holding manifest.json are
    # read as that folder (as `tar -cf b.tar bundle/` packs); otherwise the manifest is at the top.
    top = PurePosixPath()
    if PurePosixPath(MANIFEST) not in seen:
        firsts = {rel.parts[0] for _, rel in plan if rel.parts}
        if len(firsts) != 1 or PurePosixPath(*firsts, MANIFEST) not in seen:
            raise UserError(f"{source} has no {MANIFEST} at its top (nor in one top-level "
                            f"folder): not a proteus-edge bundle")
        top = PurePosixPath(*firsts)
    files = {rel for m, rel in plan if m.isfile()}
    out = []
    for m, rel in plan:
        for parent in rel.parents:
            if parent in files:
                raise UserError(f"{source}: member {m.name} sits under the file {parent}")
        if rel == top or not rel.parts:
            if m.isfile():
                raise UserError(f"{source}: member {m.name} is a file where the bundle's "
                                f"folder is")
            continue
        rel = rel.relative_to(top)
        if rel.name in (MANIFEST, SIGNATURE) and len(rel.parts) > 1:
            raise UserError(f"{source}: member {m.name} is a nested {rel.name}; a bundle has "
                            f"one, at its top")
        if rel.name == MANIFEST and not m.isfile():
            raise UserError(f"{source}: member {m.name} is not a file")
        out.append((m, rel))
    return out


def unpack_bundle(source: Path, dest: Path) -> Path:
    """A bundle directory copied, or a bundle .tar unpacked, into `dest` (created; its parent
    must exist) under the bundle rules, every file and folder fsynced. The result still has to
    pass load_bundle(dest), which refuses files the manifest does not list."""
    source, dest = Path(source), Path(dest)
    if source.is_dir():
        entries = list(_entries(source, source))
        if (PurePosixPath(MANIFEST), False) not in entries:
            raise UserError(f"{source} has no {MANIFEST}: not a proteus-edge bundle")
        dest.mkdir()
        folders = [dest]
        for rel, is_dir in entries:
            target = dest / rel
            if is_dir:
                target.mkdir()
                folders.append(target)
            else:
                with open(source / rel, "rb") as fi:
                    _write_synced(fi, target)
    else:
        if not source.is_file():
            raise UserError(f"bundle {source} does not exist")
        if not tarfile.is_tarfile(source):
            raise UserError(f"{source} is neither a bundle directory nor a .tar")
        try:
            with tarfile.open(source) as tar:
                plan = _tar_plan(source, tar.getmembers())
                dest.mkdir()
                folders = {dest}
                for m, rel in plan:
                    target = dest.joinpath(*rel.parts)
                    folder = target if m.isdir() else target.parent
                    folder.mkdir(parents=True, exist_ok=True)   # the plan put no file above it
                    folders.update(p for p in (folder, *folder.parents) if dest in (p, *p.parents))
                    if m.isfile():
                        _write_synced(tar.extractfile(m), target)
        except (tarfile.TarError, EOFError) as exc:
            raise UserError(f"{source}: unreadable tar ({exc})") from None
    for folder in sorted(folders, key=lambda p: -len(p.parts)):
        fsync_dir(folder)
    return dest


@contextmanager
def opened_bundle(source: Path, trust=None, allow_unsigned: bool = False,
                  contract: bool = False) -> Iterator[Bundle]:
    """A verified Bundle from a directory (checked in place) or a .tar (unpacked by
    unpack_bundle into a temporary folder that lives as long as the with block; messages name
    the tar, not the folder)."""
    source = Path(source)
    if source.is_dir():
        yield load_bundle(source, trust, allow_unsigned, contract)
        return
    with tempfile.TemporaryDirectory(prefix="proteus-bundle-") as tmp:
        dest = Path(tmp) / "bundle"
        try:
            unpack_bundle(source, dest)
            bundle = load_bundle(dest, trust, allow_unsigned, contract)
        except UserError as exc:
            raise UserError(str(exc).replace(str(dest), str(source))) from None
        except OSError as exc:
            raise UserError(f"unpacking {source} into {tmp} failed "
                            f"({exc.strerror or exc})") from None
        yield bundle


# ------------------------------------------------------------------ writing, signing, packing
def default_release() -> int:
    """A release number that grows with time: the UTC time as YYYYMMDDHHMMSS."""
    return int(time.strftime("%Y%m%d%H%M%S", time.gmtime()))


def write_manifest(bundle: Path, fields: dict) -> Path:
    """manifest.json listing the sha256 and size of every file in the bundle folder, with
    `release` (default_release() unless the fields give one). Keys are sorted so the same
    inputs give the same bytes."""
    bundle = Path(bundle)
    files = {}
    for rel in sorted(rel.as_posix() for rel, is_dir in _entries(bundle, bundle) if not is_dir):
        if rel not in (MANIFEST, SIGNATURE):
            f = bundle / rel
            files[rel] = {"sha256": sha256_file(f), "size": f.stat().st_size}
    manifest = {"release": default_release(), **fields, "format_version": FORMAT_VERSION,
                "files": files}
    path = bundle / MANIFEST
    path.write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    (bundle / SIGNATURE).unlink(missing_ok=True)  # any old signature no longer applies
    return path


def add_platform_parity(bundle: Path, comparisons: list[dict], key: Path | None = None) -> list:
    """Record parity comparisons (deploy/parity.py's `compare`, from `selftest --parity`) in
    the manifest's `platform_parity`, one entry per machine and label (a newer one replaces
    it), and sign the new manifest with `key`. The comparisons must be of this bundle's model
    files. A signed bundle needs `key`: its old signature no longer applies."""
    bundle = Path(bundle)
    if not bundle.is_dir():
        raise UserError(f"{bundle} is not a bundle directory (add the parity before packing "
                        f"the .tar)")
    b = load_bundle(bundle)
    if b.signed and key is None:
        raise UserError(f"{bundle} is signed and adding the parity changes its manifest: pass "
                        f"--sign KEY to sign it again")
    files = b.manifest["files"]
    entries = list(b.manifest.get("platform_parity") or [])
    for c in comparisons:
        differ = sorted(n for n, sha in c["files"].items()
                        if files.get(n, {}).get("sha256") != sha)
        if differ:
            raise UserError(f"the parity report is of another bundle ({', '.join(differ)} "
                            f"differ from {bundle})")
        here, ref = c["platform"], c["reference_platform"]
        entry = {"machine": here["machine"], "label": here.get("label"), "cpu": here.get("cpu"),
                 "onnxruntime": here.get("onnxruntime"), "numpy": here.get("numpy"),
                 "opencv": here.get("opencv"), "passed": bool(c["passed"]),
                 "descriptor_cos_min": c["descriptor_cos_min"], "descriptors": c["descriptors"],
                 "top1_agree": c["top1_agree"], "top1_total": c["top1_total"],
                 "position_diff_m_max": c["position_diff_m_max"],
                 "reference_machine": ref["machine"], "reference_label": ref.get("label"),
                 "added": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        entries = [e for e in entries
                   if (e["machine"], e.get("label")) != (entry["machine"], entry["label"])]
        entries.append(entry)
    fields = {k: v for k, v in b.manifest.items() if k not in ("files", "format_version")}
    fields["platform_parity"] = entries
    write_manifest(bundle, fields)
    if key is not None:
        sign_bundle(bundle, key)
    return entries


def load_public_key(path: Path) -> Ed25519PublicKey:
    """An ed25519 public key: PEM (as `proteus-edge keygen` writes) or 64 hex characters."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"public key {path} does not exist")
    data = path.read_bytes().strip()
    try:
        if data.startswith(b"-----BEGIN"):
            key = serialization.load_pem_public_key(data)
        else:
            key = Ed25519PublicKey.from_public_bytes(bytes.fromhex(data.decode()))
    except (ValueError, UnicodeDecodeError) as exc:
        raise UserError(f"{path} is not an ed25519 public key ({exc})") from None
    if not isinstance(key, Ed25519PublicKey):
        raise UserError(f"{path} is not an ed25519 public key")
    return key


def generate_keypair(private_path: Path) -> tuple[Path, Path]:
    """ed25519 key pair: PRIVATE (PEM, mode 0600) and PRIVATE.pub (PEM)."""
    private_path = Path(private_path)
    public_path = private_path.with_name(private_path.name + ".pub")
    for p in (private_path, public_path):
        if p.exists():
            raise UserError(f"{p} exists; refusing to overwrite a key")
    key = Ed25519PrivateKey.generate()
    private_path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(private_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as fh:
        fh.write(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                   serialization.NoEncryption()))
    public_path.write_bytes(key.public_key().public_bytes(
        serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo))
    return private_path, public_path


def sign_bundle(bundle: Path, private_path: Path) -> Path:
    """Sign the exact manifest bytes; the signature sits beside the manifest."""
    private_path = Path(private_path)
    if not private_path.is_file():
        raise UserError(f"signing key {private_path} does not exist (make one with "
                        f"`proteus-edge keygen {private_path}`)")
    try:
        key = serialization.load_pem_private_key(private_path.read_bytes(), password=None)
    except (ValueError, TypeError) as exc:
        raise UserError(f"{private_path} is not an unencrypted PEM private key ({exc})") from None
    if not isinstance(key, Ed25519PrivateKey):
        raise UserError(f"{private_path} is not an ed25519 private key")
    sig = key.sign((Path(bundle) / MANIFEST).read_bytes())
    path = Path(bundle) / SIGNATURE
    path.write_text(sig.hex() + "\n")
    return path


def pack_bundle(bundle: Path, tar_path: Path) -> Path:
    """One reproducible .tar: sorted names, fixed mtime/owner/mode, files at the top."""
    bundle, tar_path = Path(bundle), Path(tar_path)
    tmp = tar_path.with_name(tar_path.name + ".tmp")
    with tarfile.open(tmp, "w", format=tarfile.PAX_FORMAT) as tar:
        for rel in sorted(rel.as_posix() for rel, is_dir in _entries(bundle, bundle)
                          if not is_dir):
            f = bundle / rel
            info = tarfile.TarInfo(rel)
            info.size, info.mtime, info.mode = f.stat().st_size, 0, 0o644
            info.uid = info.gid = 0
            info.uname = info.gname = ""
            with open(f, "rb") as fh:
                tar.addfile(info, fh)
    os.replace(tmp, tar_path)
    return tar_path
