"""How benchmark JSON names its inputs: relative to the repository, never the machine's path.

A result file committed under docs/results/ must not carry the absolute paths of the machine
that made it. `recorded_path` gives a path inside the repository relative to its root
(`models/realtime.pt`), and any other path by its name alone; the JSON records the input's
sha256 beside it (the model's, from its manifest), which is what identifies it.
"""
from __future__ import annotations

from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]


def recorded_path(path: str | Path) -> str:
    """`path` relative to the repository root when it lies inside it, else its file name."""
    resolved = Path(path).resolve()
    try:
        return resolved.relative_to(REPO_ROOT).as_posix()
    except ValueError:
        return resolved.name
