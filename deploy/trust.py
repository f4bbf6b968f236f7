"""The robot's trust store, `<root>/etc/proteus-edge/trusted/<name>.pub`: `proteus-edge trust
add|list|remove` (deploy/cli.py; over SSH through deploy/remote.py). core.bundle.TrustStore
reads it for flash, selftest, run and the service; this module writes it."""
from __future__ import annotations

import os
import re
from pathlib import Path

from cryptography.hazmat.primitives import serialization

from proteus_edge.core.bundle import TrustedKey, TrustStore, fsync_dir
from proteus_edge.core.errors import UserError

NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")


def _row(key: TrustedKey) -> dict:
    return {"name": key.name, "fingerprint": key.fingerprint, "file": str(key.path)}


def add_key(root: Path, key: Path, name: str | None = None) -> dict:
    """Trust the ed25519 public key in the file `key` as `name` (default: the file's name
    without .pub). The same key again is a no-op; another key under a taken name is refused."""
    store = TrustStore.under(root)
    new = TrustedKey.read(Path(key))            # one line when it is not an ed25519 public key
    name = new.name if name is None else name
    if not NAME.fullmatch(name):
        raise UserError(f"key name {name!r}: use letters, digits, '.', '_' and '-' (give "
                        f"--name NAME)")
    for old in store.keys():
        if old.fingerprint == new.fingerprint:
            return {**_row(old), "added": False, "store": str(store.directory)}
        if old.name == name:
            raise UserError(f"another key ({old.fingerprint}) is trusted as {name!r} in "
                            f"{store.directory}; remove it first (`proteus-edge trust remove "
                            f"{name}`) or give --name")
    store.directory.mkdir(parents=True, exist_ok=True)
    path = store.directory / f"{name}.pub"
    tmp = store.directory / f".{name}.pub.{os.getpid()}.tmp"     # not *.pub until renamed
    pem = new.public.public_bytes(serialization.Encoding.PEM,
                                  serialization.PublicFormat.SubjectPublicKeyInfo)
    with open(tmp, "wb") as fh:
        fh.write(pem)
        fh.flush()
        os.fsync(fh.fileno())
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)
    fsync_dir(store.directory)
    return {"name": name, "fingerprint": new.fingerprint, "file": str(path), "added": True,
            "store": str(store.directory)}


def list_keys(root: Path) -> dict:
    store = TrustStore.under(root)
    return {"store": str(store.directory), "keys": [_row(k) for k in store.keys()]}


def remove_key(root: Path, name: str) -> dict:
    """Stop trusting `name`; also a file there that is not a key (which makes the store
    refuse every bundle until it goes)."""
    store = TrustStore.under(root)
    path = store.directory / f"{name}.pub"
    if not NAME.fullmatch(name) or not path.is_file():
        names = sorted(p.name[:-4] for p in store.directory.glob("*.pub")) \
            if store.directory.is_dir() else []
        raise UserError(f"no trusted key named {name!r} in {store.directory} (trusted: "
                        f"{', '.join(names) or 'none'})")
    try:
        row = _row(TrustedKey.read(path))
    except UserError:
        row = {"name": name, "fingerprint": "(not a key)", "file": str(path)}
    path.unlink()
    fsync_dir(store.directory)
    return {**row, "store": str(store.directory)}
