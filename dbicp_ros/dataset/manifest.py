"""manifest.json of an ICP-error data set: what was built, from what, how, and its checksums.

The manifest holds the format and package version, the build times, the `settings` that
determine the shard contents (ICP config, initial-guess strategy, K, pairs per shard,
resampling, seed and sources; a resumed build or a merge must match them exactly), the
shard `plan`, the `job` that wrote it and the built `shards` with their sha256 (layout:
docs/architecture.md). A `--shard i/n` job writes `manifest-i-of-n.json`;
`merge_manifests` joins the parts into `manifest.json` once every planned shard is present.
"""
from __future__ import annotations

import json
import os
import re
from pathlib import Path

from dbicp_ros.errors import ConfigError, InputError
from dbicp_ros.files import atomic_write_text, utc_now

FORMAT = "dbicp-icp-error-dataset"
FORMAT_VERSION = 1
MANIFEST_NAME = "manifest.json"
SEED_DERIVATION = "numpy.random.SeedSequence(entropy=seed, spawn_key=(shard_index,))"
_PART_PATTERN = re.compile(r"^manifest-(\d+)-of-(\d+)\.json$")


def manifest_name(job_index: int = 0, job_count: int = 1) -> str:
    """manifest.json for a complete build, manifest-i-of-n.json for job i of n."""
    if job_count == 1:
        return MANIFEST_NAME
    return f"manifest-{job_index}-of-{job_count}.json"


def parse_job(text: str) -> tuple[int, int]:
    """'i/n' -> (i, n) with 0 <= i < n; ValueError otherwise."""
    match = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", str(text))
    if not match:
        raise ConfigError(f"--shard expects i/n (e.g. 0/4), got {text!r}")
    index, count = int(match.group(1)), int(match.group(2))
    if count < 1 or not 0 <= index < count:
        raise ConfigError(f"--shard {text}: need 0 <= i < n")
    return index, count


def new_manifest(settings: dict, plan: list[dict], package_version: str,
                 job_index: int = 0, job_count: int = 1) -> dict:
    """A manifest with no shard built yet."""
    now = utc_now()
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "package_version": package_version,
        "created": now,
        "updated": now,
        "settings": settings,
        "plan": {"num_shards": len(plan),
                 "num_registrations": int(sum(entry["num_registrations"] for entry in plan)),
                 "shards": plan},
        "job": {"index": job_index, "count": job_count},
        "shards": [],
    }


def record_shard(manifest: dict, entry: dict) -> None:
    """Add (or replace) a built shard's entry, keeping the list sorted by index."""
    shards = [shard for shard in manifest["shards"] if shard["index"] != entry["index"]]
    shards.append(entry)
    manifest["shards"] = sorted(shards, key=lambda shard: shard["index"])
    manifest["updated"] = utc_now()


def save_manifest(manifest: dict, path: str | os.PathLike) -> None:
    """Write the manifest atomically (temporary file, then rename)."""
    path = Path(path)
    atomic_write_text(path, json.dumps(manifest, indent=2, sort_keys=False) + "\n")


def load_manifest(path: str | os.PathLike) -> dict:
    """Read and check a manifest; ValueError names the file and what is wrong."""
    path = Path(path)
    if path.is_dir():
        path = path / MANIFEST_NAME
    if not path.is_file():
        raise InputError(f"no manifest at {path}: not a dbicp dataset folder")
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise InputError(f"{path}: not valid JSON: {error}") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise InputError(f"{path}: not a {FORMAT} manifest")
    if manifest.get("format_version") != FORMAT_VERSION:
        raise InputError(f"{path}: format_version {manifest.get('format_version')} is not "
                         f"the supported {FORMAT_VERSION}")
    for key in ("settings", "plan", "shards", "job"):
        if key not in manifest:
            raise InputError(f"{path}: manifest lacks {key!r}")
    return manifest


def settings_mismatch(a: dict, b: dict) -> list[str]:
    """Keys of `settings` whose values differ between two manifests' settings (JSON view)."""
    a_json = json.loads(json.dumps(a))
    b_json = json.loads(json.dumps(b))
    return sorted(key for key in set(a_json) | set(b_json) if a_json.get(key) != b_json.get(key))


def part_manifests(folder: str | os.PathLike) -> list[Path]:
    """The manifest-i-of-n.json files in `folder`, sorted by i."""
    folder = Path(folder)
    parts = [(int(m.group(1)), path) for path in folder.iterdir()
             if (m := _PART_PATTERN.match(path.name))]
    return [path for _, path in sorted(parts)]


def merge_manifests(manifests: list[dict], package_version: str) -> dict:
    """One complete manifest from the parts of a split build.

    Every part must have the same settings and plan; a shard built by two parts must have
    the same checksum in both. Raises ValueError when a planned shard is missing from every
    part (listing them), so a merged manifest always describes a complete data set."""
    if not manifests:
        raise InputError("merge_manifests: no manifests to merge")
    first = manifests[0]
    for other in manifests[1:]:
        differing = settings_mismatch(first["settings"], other["settings"])
        if differing:
            raise InputError(f"merge_manifests: the parts were built with different settings: {differing}")
        if other["plan"] != first["plan"]:
            raise InputError("merge_manifests: the parts hold different shard plans")
    built: dict[int, dict] = {}
    for manifest in manifests:
        for entry in manifest["shards"]:
            known = built.get(entry["index"])
            if known is not None and known["sha256"] != entry["sha256"]:
                raise InputError(f"merge_manifests: shard {entry['index']} has two different checksums")
            built[entry["index"]] = entry
    planned = {entry["index"] for entry in first["plan"]["shards"]}
    missing = sorted(planned - set(built))
    if missing:
        shown = ", ".join(str(i) for i in missing[:20]) + (" ..." if len(missing) > 20 else "")
        raise InputError(f"merge_manifests: {len(missing)} planned shards are in no part: {shown}")
    unplanned = sorted(set(built) - planned)
    if unplanned:
        raise InputError(f"merge_manifests: shards {unplanned} are not in the plan")
    merged = new_manifest(first["settings"], first["plan"]["shards"], package_version)
    merged["created"] = min(manifest["created"] for manifest in manifests)
    merged["merged_from"] = [{"job": manifest["job"], "package_version": manifest["package_version"],
                              "created": manifest["created"]} for manifest in manifests]
    merged["shards"] = [built[index] for index in sorted(built)]
    return merged
