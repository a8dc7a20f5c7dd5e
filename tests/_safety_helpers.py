"""Helpers of the issue-14 tests: hash a directory tree, corrupt stored PNG frames."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq


def tree_hash(root: Path) -> dict[str, str]:
    """sha256 of every file under ``root`` (and where every symlink points); {} if absent."""
    out = {}
    root = Path(root)
    if root.is_file():
        return {".": hashlib.sha256(root.read_bytes()).hexdigest()}
    for p in sorted(root.rglob("*")):
        if p.is_symlink():
            out[str(p.relative_to(root))] = "-> " + str(p.readlink())
        elif p.is_file():
            out[str(p.relative_to(root))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def corrupt_png_frames(root: Path, key: str, rows: list[int]) -> None:
    """Flip 64 bytes in the middle of the stored PNG of each global frame in ``rows``."""
    path = Path(root) / "data" / "chunk-000" / "file-000.parquet"
    table = pq.read_table(path)
    column = table[key].combine_chunks()
    items = column.to_pylist()
    for r in rows:
        data = bytearray(items[r]["bytes"])
        mid = len(data) // 2
        data[mid : mid + 64] = bytes(b ^ 0xFF for b in data[mid : mid + 64])
        items[r]["bytes"] = bytes(data)
    index = table.schema.get_field_index(key)
    table = table.set_column(index, table.schema.field(index), pa.array(items, type=column.type))
    pq.write_table(table, path)
