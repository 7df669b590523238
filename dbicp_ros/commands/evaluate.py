"""`dbicp evaluate`: the calibration table of every covariance method over one data set
(argument parsing and printing; dbicp_ros.training.dataset_evaluation.evaluate_dataset
computes, dbicp_ros.evaluation.report formats).

    dbicp evaluate --data data/test                                   # analytic baselines
    dbicp evaluate --data data/test --model models/realtime.pt --mc-samples 20 --trajectories

Rows and columns as in dbicp_ros.evaluation.report. Exit codes: 0 done; 1 the data set
cannot be read; 2 bad arguments, or a model that cannot be loaded or verified, or that was
trained with other ICP settings than the data set's (--allow-icp-mismatch evaluates
anyway, with a warning); 130 interrupted.
"""
from __future__ import annotations

import argparse
import sys

from dbicp_ros.commands.common import HelpFormatter, set_torch_threads
from dbicp_ros.files import atomic_write_json
from dbicp_ros.commands.exit_codes import EXIT_OK


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "evaluate", help="calibration table of every covariance method over a data set",
        description="Score the Hessian, Censi, best-constant and model covariances of the "
                    "registrations of an ICP-error data set (NNE, D_M, 95% and 99% coverage, "
                    "NLL; column names of the replay tool's metrics.json), overall, per "
                    "environment and along trajectories. constant-fit is the best constant "
                    "covariance fitted on the evaluated registrations themselves (per table), "
                    "a reference rather than a predictor. Exit codes: 0 done, 1 unreadable "
                    "data, 2 bad arguments or model, 130 interrupted.",
        formatter_class=HelpFormatter)
    parser.add_argument("--data", required=True, metavar="DIR", help="ICP-error data set folder")
    parser.add_argument("--model", default=None, metavar="PT",
                        help="exported model (models/NAME.pt) or training checkpoint (RUN_DIR/best.pt)")
    parser.add_argument("--manifest", default=None, metavar="JSON",
                        help="models manifest to verify an exported model against "
                             "(None: manifest.json beside it, when present)")
    parser.add_argument("--mc-samples", type=int, default=20, metavar="N", help="MC-dropout samples per pair")
    parser.add_argument("--seed", type=int, default=0, help="pair i uses MC-dropout seed SEED + i")
    parser.add_argument("--methods", nargs="+", default=None,
                        choices=("hessian", "censi", "constant-fit", "model", "model-aleatoric",
                                 "model-mean-corrected"),
                        help="methods to score (None: hessian censi constant-fit, plus model "
                             "with --model); 'model' adds model-aleatoric too")
    parser.add_argument("--mean-corrected", action="store_true",
                        help="add model-mean-corrected (residual xi - mean_xi)")
    parser.add_argument("--trajectories", action="store_true",
                        help="trajectory D_M per source over consecutive pairs of one guess index")
    parser.add_argument("--trajectory-guess", type=int, default=0, metavar="K",
                        help="guess index whose registrations form the trajectories")
    parser.add_argument("--by-source", action="store_true",
                        help="also score every source (sequence) of the data set alone, beside the median "
                             "speed and rotation rate of its true motion")
    parser.add_argument("--ood-environment", default=None, metavar="LABEL",
                        help="environment the model never trained on: report its mean epistemic "
                             "trace over the mean of the other environments' (the paper's Fig. 3 check)")
    parser.add_argument("--max-rotation-error-deg", type=float, default=None, metavar="DEG",
                        help="score only registrations whose true rotation error |phi| is at most "
                             "DEG degrees (ICP converged), reporting how many were left out")
    parser.add_argument("--json", default=None, metavar="OUT", help="write every number as JSON")
    parser.add_argument("--allow-icp-mismatch", action="store_true",
                        help="evaluate a model trained with other ICP settings (warning only)")
    parser.add_argument("--device", choices=("cpu", "cuda"), default="cpu",
                        help="where the network runs")
    parser.add_argument("--model-runtime", choices=("file", "compiled", "aot", "auto"), default="file",
                        help="what runs an exported model: the file's TorchScript module as it is, or a "
                             "form the node runs (compiled; aot: the artefact `dbicp compile-model` built "
                             "for this N; auto: that artefact when usable, else compiled)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's own, one per core)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from dbicp_ros.training.dataset_evaluation import evaluate_dataset
    from dbicp_ros.evaluation.report import format_evaluation

    set_torch_threads(args.threads)
    result = evaluate_dataset(
        args.data, args.model, manifest_path=args.manifest, mc_samples=args.mc_samples, seed=args.seed,
        methods=args.methods, mean_corrected=args.mean_corrected, trajectories=args.trajectories,
        by_source=args.by_source,
        trajectory_guess=args.trajectory_guess, ood_environment=args.ood_environment,
        max_rotation_error_deg=args.max_rotation_error_deg, allow_icp_mismatch=args.allow_icp_mismatch,
        device=args.device, model_runtime=args.model_runtime, progress=not args.no_progress,
        on_warning=lambda message: print(f"dbicp evaluate: warning: {message}", file=sys.stderr))
    print(format_evaluation(result))
    if args.json:
        atomic_write_json(args.json, result)
    return EXIT_OK
