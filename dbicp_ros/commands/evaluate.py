"""`dbicp evaluate`: the calibration table of every covariance method over one data set.

    dbicp evaluate --data data/test                                   # analytic baselines
    dbicp evaluate --data data/test --model models/realtime.pt --mc-samples 20 \\
        --mean-corrected --trajectories --json results/test.json

Rows: hessian, censi, constant-fit (the best constant covariance fitted on this data set
itself) and, with --model, model (combined MC-dropout covariance), model-aleatoric and
optionally model-mean-corrected; columns D_M t / r / full, 95% coverage, NNE t / r, NLL, n,
every row from dbicp_ros.evaluation.metrics.evaluate (see dbicp_ros.training.report). Then
the same per environment label, the model's aleatoric and epistemic mean traces (with
--ood-environment LABEL also the epistemic ratio of that environment to the others, see
report.epistemic_ratio), and with --trajectories the trajectory D_M per method.

A model trained on data of other ICP settings than the data set's (ICPConfig, ignoring its
`seed`) is refused (exit code 2): its covariances describe another ICP chain's errors.
--allow-icp-mismatch evaluates anyway, with a warning. Bad arguments exit with code 2.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

DEFAULT_ANALYTIC = ("hessian", "censi", "constant-fit")


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "evaluate", help="calibration table of every covariance method over a data set",
        description="Score the Hessian, Censi, best-constant and model covariances of the "
                    "registrations of an ICP-error data set (D_M, coverage, NNE, NLL), overall, "
                    "per environment and along trajectories.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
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
    parser.add_argument("--threads", type=int, default=None, help="torch threads")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        result, text = evaluate_dataset(args)
    except (ValueError, FileNotFoundError) as error:
        print(f"dbicp evaluate: error: {error}", file=sys.stderr)
        return 2
    print(text)
    if args.json:
        path = Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(result, indent=2) + "\n")
    return 0


def resolve_methods(requested, with_model: bool, mean_corrected: bool) -> list[str]:
    """The rows to compute, in table order; ValueError for model rows without a model."""
    if requested is None:
        requested = list(DEFAULT_ANALYTIC) + (["model"] if with_model else [])
    methods = []
    for method in requested:
        expanded = ["model", "model-aleatoric"] if method == "model" else [method]
        methods.extend(m for m in expanded if m not in methods)
    if mean_corrected and "model-mean-corrected" not in methods:
        methods.append("model-mean-corrected")
    model_rows = [m for m in methods if m.startswith("model")]
    if model_rows and not with_model:
        raise ValueError(f"methods {', '.join(model_rows)} need --model")
    return methods


def evaluate_dataset(args: argparse.Namespace) -> tuple[dict, str]:
    """Compute the evaluation (JSON-able dict) and its printed text."""
    import numpy as np
    import torch

    from dbicp_ros.dataset import load_dataset
    from dbicp_ros.training import report
    from dbicp_ros.training.data import icp_mismatch
    from dbicp_ros.training.predict import covariance_parts_summary, mc_predictions
    from dbicp_ros.training.weights import load_network

    if args.mc_samples < 1:
        raise ValueError(f"--mc-samples must be >= 1, got {args.mc_samples}")
    if args.seed < 0:
        raise ValueError(f"--seed must be >= 0, got {args.seed}")
    if args.threads is not None:
        if args.threads < 1:
            raise ValueError(f"--threads must be >= 1, got {args.threads}")
        torch.set_num_threads(args.threads)
    if not Path(args.data).exists():
        raise FileNotFoundError(f"--data {args.data}: no such data set folder")
    dataset = load_dataset(args.data)
    methods = resolve_methods(args.methods, args.model is not None, args.mean_corrected)
    if args.ood_environment is not None and args.model is None:
        raise ValueError("--ood-environment needs --model")
    warnings = []
    network = None
    if args.model is not None:
        network = load_network(args.model, eager=False, manifest_path=args.manifest)
        if args.device == "cuda":
            if not torch.cuda.is_available():
                raise ValueError("--device cuda: CUDA is not available here")
            network.model.to("cuda")
        data_icp = dataset.icp_config.to_dict()
        if network.icp_config is None:
            warnings.append(f"{args.model} records no ICP settings; cannot check them against the data")
        else:
            differing = icp_mismatch(network.icp_config, data_icp)
            if differing:
                message = (f"{args.model} was trained on data of other ICP settings than {args.data} "
                           f"(differing: {', '.join(f'{k}: model {network.icp_config.get(k)!r} vs data {data_icp.get(k)!r}' for k in differing)})")
                if not args.allow_icp_mismatch:
                    raise ValueError(message + "; pass --allow-icp-mismatch to evaluate anyway")
                warnings.append(message)
    for message in warnings:
        print(f"dbicp evaluate: warning: {message}", file=sys.stderr)

    fields = ["xi", "cov_hessian", "cov_censi", "environment"]
    if network is not None or args.trajectories:
        fields += ["T_hat"]
    if network is not None:
        fields += ["reading_points", "reference_points"]
    if args.trajectories:
        fields += ["T_gt", "source_index", "pair_index", "guess_index"]
    arrays = dataset.arrays(fields)
    total = len(arrays["xi"])
    if args.max_rotation_error_deg is not None:
        if not args.max_rotation_error_deg > 0.0:
            raise ValueError(f"--max-rotation-error-deg must be > 0, got {args.max_rotation_error_deg}")
        keep = np.linalg.norm(arrays["xi"][:, 3:], axis=1) <= np.radians(args.max_rotation_error_deg)
        if not keep.any():
            raise ValueError(f"no registration has a rotation error within {args.max_rotation_error_deg} deg")
        arrays = {key: value[keep] for key, value in arrays.items()}
    xi = arrays["xi"]
    labels = sorted(set(arrays["environment"].tolist()))
    if args.ood_environment is not None and args.ood_environment not in labels:
        # Checked before the (long) prediction; report.epistemic_ratio checks it again.
        raise ValueError(f"--ood-environment {args.ood_environment!r} is not in the data set "
                         f"(labels: {', '.join(labels)})")

    prediction = None
    if network is not None:
        prediction = mc_predictions(network.model, arrays["reading_points"], arrays["reference_points"],
                                    arrays["T_hat"], args.mc_samples, seed=args.seed,
                                    progress=not args.no_progress, description="model")
    estimates = report.method_estimates(arrays, methods, prediction)
    table = report.evaluate_methods(xi, estimates)
    environments = report.environment_rows(arrays["environment"])
    by_environment = {label: report.evaluate_methods(xi, estimates, rows) for label, rows in environments.items()}

    result = {"data": str(Path(args.data).resolve()), "num_registrations": int(len(xi)),
              "num_left_out": int(total - len(xi)), "max_rotation_error_deg": args.max_rotation_error_deg,
              "icp_config": dataset.icp_config.to_dict(), "methods": table,
              "by_environment": by_environment, "warnings": warnings}
    heading = f"{args.data}: {len(xi)} registrations"
    if args.max_rotation_error_deg is not None:
        heading += (f" ({total - len(xi)} of {total} left out: true rotation error above "
                    f"{args.max_rotation_error_deg:g} deg)")
    lines = [heading, report.format_table(table)]
    if len(environments) > 1:
        for label, rows in by_environment.items():
            lines += ["", report.format_table(rows, title=f"environment {label}")]
    if prediction is not None:
        parts = {"all": covariance_parts_summary(prediction)}
        parts.update({label: covariance_parts_summary(prediction, rows) for label, rows in environments.items()})
        result["model"] = {**network.describe(), "mc_samples": args.mc_samples, "seed": args.seed,
                           "covariance_parts": parts}
        columns = (("tr al t m2", "trace_aleatoric_t"), ("tr ep t m2", "trace_epistemic_t"),
                   ("ep share t", "epistemic_share_t"), ("tr al r rad2", "trace_aleatoric_r"),
                   ("tr ep r rad2", "trace_epistemic_r"), ("ep share r", "epistemic_share_r"))
        lines += ["", report.format_table(parts, columns, row_label="environment",
                                          title=f"model covariance parts (mean traces, N = {args.mc_samples})")]
        if args.ood_environment is not None:
            ratio = report.epistemic_ratio(parts, args.ood_environment)
            result["model"]["epistemic_ratio"] = ratio
            lines += ["", f"epistemic ratio, {args.ood_environment} over the mean of "
                          f"{', '.join(ratio['reference_environments'])}: translation "
                          f"{ratio['translation']:.3g}, rotation {ratio['rotation']:.3g}"]
    if args.trajectories:
        trajectories = report.evaluate_trajectories(arrays, estimates, args.trajectory_guess)
        result["trajectories"] = trajectories
        lines += ["", report.format_table(trajectories["pooled"], report.TRAJECTORY_COLUMNS,
                                          title=f"trajectories (guess {args.trajectory_guess}, "
                                                f"{len(trajectories['chains'])} chains; D_M: RMS over steps)")]
        per_chain = {f"source {c['source_index']} {c['environment']} pairs {c['first_pair']}-"
                     f"{c['first_pair'] + c['steps'] - 1}": {"steps": c["steps"],
                                                              **{m: v["dm_full"] for m, v in c["methods"].items()}}
                     for c in trajectories["chains"]}
        lines += ["", report.format_table(per_chain, [("steps", "steps")] + [(m, m) for m in methods],
                                          title="trajectory D_M full per chain", row_label="chain")]
    return result, "\n".join(lines)
