"""What a training run writes besides checkpoints (rank 0 only): `metrics.jsonl`, the loss
curve `loss_curve.png` and `summary.json`.

metrics.jsonl holds one JSON object a line, each with "type" and "global_step":
    {"type": "session", "event": "start" | "stop", ...}   a session began or ended
    {"type": "step", "epoch", "global_step", "nll", "lr"}  every --log-every steps
    {"type": "epoch", "epoch", "global_step", "train_nll", "val": {...}, ...}
On --resume, lines with a global_step beyond the checkpoint's are dropped first (written
after the checkpoint by a session that was killed), so the log matches the state the run
continues from.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

from dbicp_ros.files import atomic_write, atomic_write_text

METRICS_NAME = "metrics.jsonl"
CURVE_NAME = "loss_curve.png"
SUMMARY_NAME = "summary.json"


def _jsonable(value):
    """Floats that JSON cannot hold (inf, nan) become None."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {key: _jsonable(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(item) for item in value]
    return value


def append_record(run_dir: Path, record: dict) -> None:
    with open(Path(run_dir) / METRICS_NAME, "a") as stream:
        stream.write(json.dumps(_jsonable(record)) + "\n")


def read_records(run_dir: Path) -> list[dict]:
    path = Path(run_dir) / METRICS_NAME
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def truncate_records(run_dir: Path, global_step: int) -> None:
    """Keep only the records with global_step <= `global_step` (see the module doc)."""
    path = Path(run_dir) / METRICS_NAME
    if not path.is_file():
        return
    kept = [record for record in read_records(run_dir) if record.get("global_step", 0) <= global_step]
    atomic_write_text(path, "".join(json.dumps(record) + "\n" for record in kept))


def write_summary(run_dir: Path, summary: dict) -> Path:
    path = Path(run_dir) / SUMMARY_NAME
    return atomic_write_text(path, json.dumps(_jsonable(summary), indent=2) + "\n")


def write_loss_curve(run_dir: Path, history: list[dict], best_epoch: int | None) -> Path:
    """loss_curve.png: training NLL and validation NLL (nats, physical units) per epoch."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    epochs = [record["epoch"] + 1 for record in history]

    def series(key_path):
        values = []
        for record in history:
            value = record
            for key in key_path:
                value = value.get(key) if isinstance(value, dict) else None
            values.append(float("nan") if value is None else float(value))
        return values

    figure, axis = plt.subplots(figsize=(7, 4.5), dpi=110)
    axis.plot(epochs, series(["train_nll"]), "o-", label="train NLL (one dropout pass, with mean)")
    axis.plot(epochs, series(["val", "nll"]), "s-",
              label="validation NLL (MC dropout, combined covariance)")
    axis.plot(epochs, series(["val_mean_corrected", "nll"]), "^--", alpha=0.7,
              label="validation NLL, mean-corrected")
    if best_epoch is not None:
        axis.axvline(best_epoch + 1, color="0.6", linestyle=":", label=f"best (epoch {best_epoch + 1})")
    axis.set_xlabel("epoch")
    axis.set_ylabel("mean Gaussian NLL of xi [nats]")
    axis.grid(alpha=0.3)
    axis.legend(fontsize=8)
    figure.tight_layout()
    path = Path(run_dir) / CURVE_NAME
    try:
        atomic_write(path, lambda temporary: figure.savefig(temporary, format="png"))
    finally:
        plt.close(figure)
    return path
