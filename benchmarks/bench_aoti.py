"""torch.export + AOTInductor of the covariance network against the compiled TorchScript
form the node runs (dbicp_ros/model/runtime.py), on one pair; printed as JSON.

The shipped file is loaded and verified (dbicp_ros.model.loader.load_network), its network rebuilt
with BatchNorm folded (what `compile_for_inference` scripts), exported with `torch.export`
for one N (the sample count is a Python int, so it is baked into the graph) and compiled
ahead of time with AOTInductor (`torch._inductor.aoti_compile_and_package`, a C++ build: it
needs a compiler). Then, on the same synthetic 2048 + 2048-point pair (bench_model.py's):

The whole forward does not export (the sampler's data-dependent index count, recorded as
"full_forward"); what is exported is `predict_with_levels` with both clouds' sampling and
grouping given (the node computes them beside ICP or reuses the previous scan's), and both
forms are timed on that same call.

- outputs: with every dropout off (the deterministic function the masks act on) both forms
  must give the same mean and aleatoric covariance (max relative difference reported); with
  dropout on their masks come from different generators, so only the spread is compared;
- time: median / p90 wall and calling-thread CPU ms of a call, one torch thread, for each N.

The artefact is built and checked by the library (dbicp_ros.model.aot.build_artefact, what
`dbicp compile-model` runs: a dropout-free twin for the load check; static shapes, both
clouds at the model's icp_config.num_samples points, which must be the bench pair's 2048)
in a temporary folder, and loaded as the node loads it (load_artefact); nothing is kept
(docs/benchmarks.md, issue 12).

    .venv/bin/python benchmarks/bench_aoti.py [--model models/realtime.pt] [--samples 1 20]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
import traceback
import warnings
from pathlib import Path

import torch

from bench_model import synthetic_pair, time_forward  # benchmarks/, beside this script
from provenance import recorded_path

REPO_ROOT = Path(__file__).resolve().parents[1]


class FullForward(torch.nn.Module):
    """forward(reading, reference, T_hat) of the network, N fixed, no seed."""

    def __init__(self, network: torch.nn.Module, num_samples: int):
        super().__init__()
        self.network, self.num_samples = network, int(num_samples)

    def forward(self, reading: torch.Tensor, reference: torch.Tensor, T_hat: torch.Tensor):
        return self.network(reading, reference, T_hat, self.num_samples, -1)


def build_full_forward(network: torch.nn.Module, num_samples: int, pair: tuple, package: Path) -> None:
    """Export and compile the whole forward (raises: it does not export, see the docstring)."""
    with torch.no_grad():
        exported = torch.export.export(FullForward(network, num_samples).eval(), pair, strict=False)
    torch._inductor.aoti_compile_and_package(exported, package_path=str(package))


def error_text(error: BaseException) -> str:
    first = str(error).splitlines()[0] if str(error) else ""
    return f"{type(error).__name__}: {first}"


def relative_difference(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a.double() - b.double()).abs().max() / max(float(a.double().abs().max()), 1e-300))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default=str(REPO_ROOT / "models" / "realtime.pt"))
    parser.add_argument("--samples", nargs="+", type=int, default=[1, 20])
    parser.add_argument("--repeats", type=int, default=30)
    args = parser.parse_args(argv)
    from dbicp_ros.model.loader import load_network
    from dbicp_ros.model.aot import build_artefact, load_artefact
    from dbicp_ros.model.runtime import compile_for_inference, dropout_layers, dropout_off, inference_network

    torch.set_num_threads(1)
    warnings.filterwarnings("ignore", message=".*torch.jit.*deprecated.*")
    stored = load_network(args.model, exported_only=True)
    file_module, metadata = stored.model, stored.metadata
    scripted = compile_for_inference(file_module, metadata)  # what the node runs
    pair = synthetic_pair()
    report = {"benchmark": "bench_aoti", "torch": torch.__version__, "threads": torch.get_num_threads(),
              "model": recorded_path(args.model), "sha256": metadata["model_sha256"],
              "num_points": int(pair[0].shape[0]), "load_average_before": [round(v, 2) for v in os.getloadavg()],
              "compilers": {name: next((str(Path(p) / name) for p in os.environ.get("PATH", "").split(os.pathsep)
                                        if (Path(p) / name).exists()), None) for name in ("g++", "cc")},
              "runs": {}}
    with torch.no_grad():
        levels = (scripted.compiled.cloud_levels(pair[0]), scripted.compiled.cloud_levels(pair[1]))
    with_levels = (*pair, *levels)
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        try:  # the whole forward, sampling and grouping included
            build_full_forward(inference_network(file_module, metadata), args.samples[-1], pair, folder / "full.pt2")
            report["full_forward"] = "builds"
        except Exception as error:  # noqa: BLE001 - the measurement reports why it cannot build
            report["full_forward"] = {"build_error": error_text(error),
                                      "traceback_tail": traceback.format_exc().splitlines()[-6:-1]}
        for n in args.samples:
            entry: dict = {"graph": "predict_with_levels (both clouds' cloud_levels given, computed by "
                                    "the TorchScript form), the point counts of the model's icp num_samples"}
            try:
                start = time.perf_counter()
                sidecar = build_artefact(file_module, metadata, n, folder)
                build_s = time.perf_counter() - start
                ahead = load_artefact(scripted, metadata, n, [folder])
                recorded = json.loads(sidecar.read_text())
                twin = torch._inductor.aoti_load_package(str(folder / recorded["files"]["check"]["name"]))
                with dropout_off(dropout_layers(scripted.compiled)), torch.no_grad():
                    expected = scripted.compiled.predict_with_levels(*with_levels, n, 0)
                    got = twin(*with_levels)
            except Exception as error:  # noqa: BLE001
                entry["build_error"] = error_text(error)
                entry["traceback_tail"] = traceback.format_exc().splitlines()[-6:-1]
                report["runs"][f"N={n}"] = entry
                continue
            aoti = ahead.aot
            entry.update({"build_and_check_s (both graphs)": round(build_s, 1),
                          "dropout_off_max_relative_difference": {
                              "mean_xi": relative_difference(expected[0], got[0]),
                              "cov_aleatoric": relative_difference(expected[1], got[1])}})
            with torch.no_grad():
                calls = {"torchscript": lambda: scripted.compiled.predict_with_levels(*with_levels, n, -1),
                         "aoti": lambda: aoti(*with_levels)}
                entry["median_std_of_total_cov_over_10_calls"] = {
                    name: torch.stack([torch.diagonal(out[1] + out[2]) for out in (call() for _ in range(10))]
                                      ).sqrt().median(0).values.tolist() for name, call in calls.items()}
            entry["torchscript_compiled"] = time_forward(
                lambda r, q, t, _n: scripted.compiled.predict_with_levels(r, q, t, *levels, n, -1), pair, n,
                args.repeats, warmup=5)
            entry["aoti"] = time_forward(lambda r, q, t, _n: aoti(r, q, t, *levels), pair, n, args.repeats,
                                         warmup=5)
            report["runs"][f"N={n}"] = entry
    report["load_average_after"] = [round(v, 2) for v in os.getloadavg()]
    json.dump(report, sys.stdout, indent=2)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
