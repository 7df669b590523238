"""File helpers every writer and reader of the package shares: sha256 of a file, atomic
writes, the UTC time stamp written into records.

- `file_sha256(path)`: hex sha256 of a file's bytes, read in 1 MiB blocks.
- `atomic_write(path, write)`: `write(temporary_path)` fills a temporary file in the same
  folder (named `.<name>.tmp-<pid>-<random>`, so a folder's leftovers of a killed writer
  match `.<name>.tmp-*`), which then replaces `path` by `os.replace` (readers see the old
  file or the new one, never a partial one); the temporary file is removed on failure.
  The result is world-readable (0644). `atomic_write_text(path, text)` for text.
- `utc_now()`: the current time as ISO 8601 UTC with seconds,
  "YYYY-MM-DDTHH:MM:SS+00:00".
"""
from __future__ import annotations

import datetime
import hashlib
import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any, Callable, TypeVar

READ_BLOCK_BYTES = 1 << 20
FILE_MODE = 0o644
TEMPORARY_MARK = ".tmp-"  # a temporary file of `name` is `.{name}{TEMPORARY_MARK}...`

Result = TypeVar("Result")


def file_sha256(path: str | os.PathLike) -> str:
    """Hex sha256 of the bytes of the file at `path` (OSError when it cannot be read)."""
    digest = hashlib.sha256()
    with open(path, "rb") as stream:
        for block in iter(lambda: stream.read(READ_BLOCK_BYTES), b""):
            digest.update(block)
    return digest.hexdigest()


def temporary_pattern(name: str) -> str:
    """The glob pattern of the temporary files `atomic_write` makes for a file `name`."""
    return f".{name}{TEMPORARY_MARK}*"


def atomic_write(path: str | os.PathLike, write: Callable[[Path], Result]) -> Result:
    """Call `write(temporary)` on a new temporary file beside `path`, then rename it over
    `path`; returns what `write` returned. On any error (or Ctrl-C) the temporary file is
    removed and `path` is left as it was."""
    path = Path(path)
    fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}{TEMPORARY_MARK}{os.getpid()}-")
    os.close(fd)
    temporary = Path(name)
    try:
        result = write(temporary)
        os.chmod(temporary, FILE_MODE)  # mkstemp makes 0600
        os.replace(temporary, path)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise
    return result


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write `text` (UTF-8) to `path` atomically (`atomic_write`); returns the path."""
    atomic_write(path, lambda temporary: temporary.write_text(text, encoding="utf-8"))
    return Path(path)


def utc_now() -> str:
    """The current time, ISO 8601 UTC with seconds ("YYYY-MM-DDTHH:MM:SS+00:00")."""
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def atomic_write_json(path: str | os.PathLike, document: Any) -> Path:
    """`document` as indented JSON at `path`, atomically (parent folders created); numpy
    arrays and scalars become lists and numbers, NaN and infinities null (valid JSON)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write_text(path, json.dumps(jsonable(document), indent=2) + "\n")


def jsonable(value: Any) -> Any:
    """`value` as JSON can hold it: numpy arrays and scalars as lists and numbers, NaN and
    infinities as None (null)."""
    if isinstance(value, dict):
        return {key: jsonable(v) for key, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if hasattr(value, "tolist"):  # numpy arrays and scalars
        return jsonable(value.tolist())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
