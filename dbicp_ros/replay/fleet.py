"""Many recordings: each input replayed on its own (optionally in worker processes) into its
own sub-folder of the output, and a pooled metrics.json over all their pairs.

Inputs are independent, so a fleet splits across machines by input: `--shard i/n` keeps the
inputs whose position in the sorted input list is i modulo n (as the data set builder
shards its sources). The pooled `DIR/metrics.json` has the schema of a single replay (rows
per method over every pair of every input, trajectory null since trajectories do not
pool) plus `inputs`: one row per input with its folder, pairs and every method's dm_6,
cover95 and nll. Only inputs with ground truth pool; the others are replayed for their
trajectories alone.
"""
from __future__ import annotations

import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Sequence

import numpy as np

from dbicp_ros.errors import ConfigError
from dbicp_ros.replay.run import ReplayOptions, has_ground_truth, run_replay, write_replay_outputs


def parse_shard(text: str | None) -> tuple[int, int]:
    """'i/n' -> (i, n) with 0 <= i < n; None -> (0, 1)."""
    if text is None:
        return 0, 1
    try:
        i, n = (int(part) for part in text.split("/"))
    except ValueError:
        raise ConfigError(f"--shard must be i/n (e.g. 0/4), got {text!r}") from None
    if not 0 <= i < n:
        raise ConfigError(f"--shard {text}: need 0 <= i < n")
    return i, n


def shard_inputs(inputs: Sequence[Path], shard: tuple[int, int]) -> list[Path]:
    """The inputs of shard (i, n): positions i, i + n, ... of the sorted input list."""
    i, n = shard
    return [p for k, p in enumerate(sorted(Path(p) for p in inputs)) if k % n == i]


def sub_folders(inputs: Sequence[Path]) -> list[str]:
    """One distinct sub-folder name per input: its name, suffixed by its position on a clash."""
    names = [Path(p).name or "input" for p in inputs]
    return [f"{name}-{k}" if names.count(name) > 1 else name for k, name in enumerate(names)]


def _replay_one(job: tuple[Path, Path, ReplayOptions]) -> dict:
    path, out, options = job
    run = run_replay(path, options)
    _, document = write_replay_outputs(run, out)
    scored = has_ground_truth(run)
    xi = np.stack([r.xi for r in run.records]) if scored else None
    covs = {m: np.stack([r.covs[m] for r in run.records]) for m in run.estimators.methods} if scored else {}
    return {"input": str(path), "folder": out.name, "xi": xi, "covs": covs, "document": document,
            "indices": np.array([r.index for r in run.records]), "interrupted": run.interrupted,
            "pairs": len(run.records)}


def replay_fleet(inputs: Sequence[Path], out: Path, options: ReplayOptions, workers: int = 1) -> dict:
    """Replay every input into out/<name>/ and write the pooled out/metrics.json; returns
    the pooled document. Workers > 1 run inputs in parallel processes (spawned)."""
    from dbicp_ros.evaluation.replay_metrics import failure_summary, method_rows
    from dbicp_ros.evaluation.replay_report import method_names
    from dbicp_ros.replay.outputs import write_json

    if workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {workers}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    jobs = [(Path(p), out / name, options) for p, name in zip(inputs, sub_folders(inputs))]
    if workers == 1 or len(jobs) == 1:
        results = [_replay_one(job) for job in jobs]
    else:
        quiet = [(p, o, _without_progress(opts)) for p, o, opts in jobs]
        with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            results = list(pool.map(_replay_one, quiet))
    scored = [r for r in results if r["xi"] is not None]  # the inputs with ground truth pool
    document: dict = {}
    fitted = None
    if scored:
        xi = np.concatenate([r["xi"] for r in scored])
        methods = list(scored[0]["covs"])
        covs = {m: np.concatenate([r["covs"][m] for r in scored]) for m in methods}
        rows, fitted = method_rows(xi, covs)
        for row in rows.values():
            row["trajectory"] = None
        document = dict(rows)
        failure_covs = dict(covs) if fitted is None else {**covs, "constant-fit": fitted}
        document["failures"] = failure_summary(xi, failure_covs, np.concatenate([r["indices"] for r in scored]),
                                               options.failure_threshold)
    document["inputs"] = [
        {"input": r["input"], "folder": r["folder"], "pairs": int(r["pairs"]), "interrupted": r["interrupted"],
         **{m: {k: r["document"][m][k] for k in ("dm_6", "cover95", "nll")}
            for m in method_names(r["document"])}}
        for r in results]
    document["meta"] = {**(scored or results)[0]["document"]["meta"], "input": [r["input"] for r in results],
                        "pairs": int(sum(len(r["xi"]) for r in scored)), "pooled_inputs": len(scored),
                        "ground_truth": bool(scored),
                        "constant_fit_std": None if fitted is None else np.sqrt(np.diag(fitted)).tolist()}
    write_json(out / "metrics.json", document)
    return document


def _without_progress(options: ReplayOptions) -> ReplayOptions:
    import dataclasses

    return dataclasses.replace(options, progress=False)
