"""Helpers of the data tests."""

from __future__ import annotations

from pathlib import Path


def leftovers(folder: Path) -> list[str]:
    """Names of temporary (partial) files or folders left in ``folder``."""
    return sorted(p.name for p in folder.iterdir() if ".partial" in p.name or ".old" in p.name)


def truncate(path: Path, fraction: float, out: Path) -> Path:
    """A copy of ``path`` cut to ``fraction`` of its bytes."""
    data = path.read_bytes()
    out.write_bytes(data[: int(len(data) * fraction)])
    return out
