"""Small filesystem helpers: file modes that honour the umask, and file digests."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path


def current_umask() -> int:
    """The process umask (read without changing it for longer than one call)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def honour_umask(path: str | Path) -> None:
    """Give a file the mode a plain ``open(path, "w")`` would: ``0o666 & ~umask``.

    ``tempfile.mkstemp`` and safetensors' atomic writes create files ``0600`` whatever the
    umask; call this on such a file (before renaming it into place).
    """
    os.chmod(path, 0o666 & ~current_umask())


def file_digest(path: str | Path, chunk: int = 1 << 20) -> str:
    """The sha256 of a file's bytes, hex."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def file_record(path: str | Path) -> dict[str, int | str]:
    """``{"bytes": size, "sha256": digest}`` of a file (what checkpoint manifests store)."""
    return {"bytes": Path(path).stat().st_size, "sha256": file_digest(path)}
