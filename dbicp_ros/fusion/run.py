"""`run_fusion(folder, options)`: read a replay folder (fusion.inputs), simulate the fixes
once (fusion.fixes), solve each method's graph in batch and with iSAM2 (fusion.graph) and
score it (fusion.scoring); `write_fusion_outputs(result, out)` writes fusion.json,
fixes.csv, report.md and fusion.png under `out` and nothing elsewhere (fusion.report).

Every method's graph has the same nodes, motions, anchor and fixes (one `Fixes`, drawn
once); only the edges' covariances differ.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dbicp_ros.fusion.fixes import FixOptions, Fixes, simulate_fixes
from dbicp_ros.fusion.graph import Edges, GraphSettings, Solution, odometry_chain, solve_batch, solve_isam2
from dbicp_ros.fusion.inputs import KISS_ICP_VARIANCE, FusionInput, load_replay
from dbicp_ros.fusion.scoring import position_scores, solution_scores


@dataclass(frozen=True)
class FuseOptions:
    """methods (None: every method of the replay, then `fixed`), fixes, fixed_variance
    (position m^2, orientation rad^2 of `fixed`), graph (anchor and solver settings),
    plots, progress (a tqdm bar on stderr)."""

    methods: tuple[str, ...] | None = None
    fixes: FixOptions = field(default_factory=FixOptions)
    fixed_variance: tuple[float, float] = KISS_ICP_VARIANCE
    graph: GraphSettings = field(default_factory=GraphSettings)
    plots: bool = True
    progress: bool = True


@dataclass(frozen=True)
class MethodResult:
    """One method: the batch and the online iSAM2 solutions, iSAM2's final poses, the
    scores (fusion.json row) and the solve time (s)."""

    batch: Solution
    isam2: Solution
    isam2_final: np.ndarray
    row: dict
    solve_time_s: float


@dataclass(frozen=True)
class FusionResult:
    """The input, the fixes, the options, method -> MethodResult, the odometry chain
    (M, 4, 4) with its position scores, and the run time (s)."""

    input: FusionInput
    fixes: Fixes
    options: FuseOptions
    methods: dict[str, MethodResult]
    odometry: np.ndarray
    odometry_scores: dict
    run_time_s: float


def edges_of(data: FusionInput, method: str) -> Edges:
    """The graph edges of `method`."""
    return Edges(reference=data.reference, reading=data.reading, T_rel=data.T_rel, cov=data.covs[method])


def fuse_method(data: FusionInput, fixes: Fixes, method: str, settings: GraphSettings) -> MethodResult:
    """Solve and score one method's graph."""
    started = time.perf_counter()
    edges = edges_of(data, method)
    batch = solve_batch(data.nodes, edges, fixes, settings)
    online, final = solve_isam2(data.nodes, edges, fixes, settings)
    row = solution_scores(batch.poses, batch.covs, data.truth, fixes.in_outage)
    row["isam2"] = solution_scores(online.poses, online.covs, data.truth, fixes.in_outage)
    row["isam2"]["final"] = position_scores(final, data.truth, fixes.in_outage)
    row["lm_iterations"] = batch.iterations
    return MethodResult(batch=batch, isam2=online, isam2_final=final, row=row,
                        solve_time_s=time.perf_counter() - started)


def run_fusion(folder: str | Path, options: FuseOptions = FuseOptions()) -> FusionResult:
    """Fuse every method of the replay folder (module docstring); ConfigError for an
    unusable folder or options."""
    from tqdm import tqdm

    started = time.perf_counter()
    data = load_replay(folder, options.methods, options.fixed_variance)
    fixes = simulate_fixes(data.stamps, data.truth[:, :3, 3], options.fixes)
    chain = odometry_chain(data.nodes, edges_of(data, data.methods[0]))
    results: dict[str, MethodResult] = {}
    for method in tqdm(data.methods, desc=f"fuse {Path(folder).name}", unit="method",
                       disable=not options.progress, dynamic_ncols=True):
        results[method] = fuse_method(data, fixes, method, options.graph)
    return FusionResult(input=data, fixes=fixes, options=options, methods=results, odometry=chain,
                        odometry_scores=position_scores(chain, data.truth, fixes.in_outage),
                        run_time_s=time.perf_counter() - started)


def write_fusion_outputs(result: FusionResult, out: str | Path) -> tuple[dict[str, Path], dict]:
    """Write the report folder `out` (created); returns (name -> path written, the
    fusion.json document)."""
    from dbicp_ros.errors import InputError
    from dbicp_ros.files import atomic_write_json, atomic_write_text
    from dbicp_ros.fusion import report

    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise InputError(f"--out {out}: cannot create the folder: {error}") from None
    document = report.fusion_document(result)
    written = {"fusion.json": out / "fusion.json", "fixes.csv": out / "fixes.csv"}
    atomic_write_json(written["fusion.json"], document)
    atomic_write_text(written["fixes.csv"], report.fixes_csv(result))
    image = None
    if result.options.plots:
        image = report.PLOT_FILE
        written[image] = report.plot_fusion(out / image, result)
    written["report.md"] = out / "report.md"
    atomic_write_text(written["report.md"], report.report_markdown(document, image))
    return written, document
