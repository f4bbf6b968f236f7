"""Write, sign and pack bundles (the format is defined and verified in core/bundle.py)."""
from __future__ import annotations

import json
import os
import tarfile
from pathlib import Path

from proteus_edge.core.bundle import FORMAT_VERSION, MANIFEST, SIGNATURE, sha256_file
from proteus_edge.core.errors import UserError


def write_manifest(bundle: Path, fields: dict) -> Path:
    """manifest.json listing the sha256 and size of every file in the bundle folder.
    Keys are sorted so the same inputs give the same bytes."""
    bundle = Path(bundle)
    files = {}
    for f in sorted(bundle.rglob("*")):
        rel = f.relative_to(bundle).as_posix()
        if f.is_file() and rel not in (MANIFEST, SIGNATURE):
            files[rel] = {"sha256": sha256_file(f), "size": f.stat().st_size}
    manifest = {**fields, "format_version": FORMAT_VERSION, "files": files}
    path = bundle / MANIFEST
    path.write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    (bundle / SIGNATURE).unlink(missing_ok=True)  # any old signature no longer applies
    return path


def generate_keypair(private_path: Path) -> tuple[Path, Path]:
    """ed25519 key pair: PRIVATE (PEM, mode 0600) and PRIVATE.pub (PEM)."""
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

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
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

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
    """One reproducible .tar: sorted names, fixed mtime/owner/mode, no compression header time."""
    bundle, tar_path = Path(bundle), Path(tar_path)
    tmp = tar_path.with_name(tar_path.name + ".tmp")
    with tarfile.open(tmp, "w", format=tarfile.PAX_FORMAT) as tar:
        for f in sorted(p for p in bundle.rglob("*") if p.is_file()):
            info = tarfile.TarInfo(f.relative_to(bundle).as_posix())
            info.size, info.mtime, info.mode = f.stat().st_size, 0, 0o644
            info.uid = info.gid = 0
            info.uname = info.gname = ""
            with open(f, "rb") as fh:
                tar.addfile(info, fh)
    os.replace(tmp, tar_path)
    return tar_path
