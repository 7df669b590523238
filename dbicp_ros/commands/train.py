"""`dbicp train`: train or fine-tune the covariance network (see dbicp_ros.training.trainer).

    dbicp train --data data/train --val data/val --config realtime --out runs/realtime \\
        --epochs 30 --batch-size 8 --lr 1e-3 --max-minutes 50 --resume
    dbicp train ... --init-from models/realtime.pt --epochs 10 --lr 2e-4   # fine-tune
    dbicp train ... --nproc 2     # or: torchrun --nproc_per_node 2 -m dbicp_ros.commands.train ...

Exit codes (dbicp_ros.commands.exit_codes): 0 all epochs done, 3 (EXIT_STOPPED) stopped at
the --max-minutes budget after writing the checkpoint (the same command with --resume
continues), 2 bad arguments, configuration, data settings or model, 1 unreadable data, 130
interrupted (the last checkpoint written is valid). A failure during training is a bug.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

from dbicp_ros.commands.common import HelpFormatter
from dbicp_ros.commands.exit_codes import EXIT_OK, EXIT_STOPPED, run_command


def add_arguments(parser: argparse.ArgumentParser) -> None:
    data = parser.add_argument_group("data")
    data.add_argument("--data", action="append", required=True, metavar="DIR",
                      help="training data set folder (dbicp dataset output); repeatable")
    data.add_argument("--val", required=True, metavar="DIR", help="validation data set folder")
    data.add_argument("--exclude-environment", action="append", default=[], metavar="LABEL",
                      help="leave the training registrations of this environment label out "
                           "(e.g. plain: the epistemic-uncertainty experiment); repeatable")
    data.add_argument("--val-max-pairs", type=int, default=None, metavar="N",
                      help="validate on N evenly spaced pairs of the validation set; None: all")
    data.add_argument("--val-mc-samples", type=int, default=8, metavar="N",
                      help="MC-dropout samples per validation pair")
    model = parser.add_argument_group("network and optimiser")
    model.add_argument("--config", default=None, metavar="NAME_OR_JSON",
                       help="network config: realtime, paper or a NetworkConfig .json file "
                            "(None: realtime; with --init-from, the parent's)")
    model.add_argument("--init-from", default=None, metavar="PATH",
                       help="start from the weights of a checkpoint (RUN_DIR/best.pt) or an exported "
                            "model (models/NAME.pt): fine-tuning")
    model.add_argument("--epochs", type=int, default=30, help="epochs in total")
    model.add_argument("--batch-size", type=int, default=8, help="registrations per step and process")
    model.add_argument("--lr", type=float, default=1e-3, help="AdamW learning rate")
    model.add_argument("--lr-decay", type=float, default=1.0, metavar="GAMMA",
                       help="learning rate factor applied after every epoch")
    model.add_argument("--weight-decay", type=float, default=0.0, help="AdamW weight decay")
    model.add_argument("--dropout", type=float, default=None, metavar="P",
                       help="dropout probability (None: the config's)")
    model.add_argument("--dropout-start", default=None, metavar="STAGE",
                       help="first stage with MC dropout (sa1, sa2, flow_embedding, sa3, sa4, up3, "
                            "up2, up1, fp0, regression, head; None: the config's)")
    model.add_argument("--dropout-masks", default=None, choices=("element", "channel"),
                       help="dropout masks per point and channel (element) or per channel, shared by the points "
                            "of a cloud, in the regression layer's and the head's point MLPs (channel); None: "
                            "the config's")
    model.add_argument("--input-alignment", default=None, choices=("estimate", "initial_guess"),
                       help="the transform the network reads each pair through: ICP's estimate T_hat "
                            "(the paper) or the initial guess T_init, known before ICP runs, so that the "
                            "node can run the network beside ICP; None: the config's, or the parent's "
                            "when fine-tuning (estimate for a parent whose metadata names none)")
    model.add_argument("--head-reads-motion", action="store_true",
                       help="give the network the pair's motion (translation and rotation of the transform it "
                            "reads the pair through) as an input of its fully connected head layers; a parent "
                            "without it gets zero weights for it, so the fine-tuning starts from what the "
                            "parent computes")
    model.add_argument("--motion-lr-factor", type=float, default=1.0, metavar="F",
                       help="learning rate of the motion weights (--head-reads-motion) over --lr: they "
                            "start at zero while the rest starts trained")
    model.add_argument("--grad-clip", type=float, default=10.0, metavar="NORM",
                       help="clip the gradient norm (0: off)")
    model.add_argument("--seed", type=int, default=0, help="seed of weights, order and dropout masks")
    model.add_argument("--best-metric", choices=("nll", "nll_mean_corrected"), default="nll",
                       help="validation metric that selects best.pt")
    run = parser.add_argument_group("run")
    run.add_argument("--out", required=True, metavar="RUN_DIR",
                     help="run folder: last.pt, best.pt, metrics.jsonl, loss_curve.png, summary.json")
    run.add_argument("--resume", action="store_true",
                     help="continue the run in --out from last.pt (starts it if there is none)")
    run.add_argument("--max-minutes", type=float, default=None, metavar="M",
                     help="stop after a checkpoint once M minutes have passed (exit code 3)")
    run.add_argument("--checkpoint-minutes", type=float, default=10.0, metavar="M",
                     help="write last.pt every M minutes within an epoch")
    run.add_argument("--nproc", type=int, default=1,
                     help="training processes to spawn on this machine (DistributedDataParallel)")
    run.add_argument("--backend", choices=("auto", "gloo", "nccl"), default="auto",
                     help="torch.distributed backend (auto: nccl on CUDA, else gloo)")
    run.add_argument("--device", choices=("cpu", "cuda", "auto"), default="cpu")
    run.add_argument("--threads", type=int, default=None,
                     help="torch threads per process (None: cores / processes; 1 is far faster on a busy machine)")
    run.add_argument("--log-every", type=int, default=20, metavar="STEPS",
                     help="a step record in metrics.jsonl every STEPS steps")
    run.add_argument("--no-progress", action="store_true", help="no progress bars")


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "train", help="train or fine-tune the covariance network",
        description="Train the Deep Bayesian ICP covariance network on ICP-error data sets: "
                    "Gaussian NLL with the LDL covariance, MC-dropout validation each epoch, "
                    "best and resumable checkpoints, loss curve, time budget, fine-tuning, "
                    "multi-process torch.distributed.",
        formatter_class=HelpFormatter)
    add_arguments(parser)
    parser.set_defaults(func=run)


def settings_from_args(args: argparse.Namespace):
    from dbicp_ros.training.trainer import TrainSettings

    return TrainSettings(
        data=tuple(args.data), val=args.val, out=args.out, config=args.config, epochs=args.epochs,
        batch_size=args.batch_size, lr=args.lr, lr_decay=args.lr_decay,
        weight_decay=args.weight_decay, dropout=args.dropout, dropout_start=args.dropout_start,
        dropout_masks=args.dropout_masks,
        input_alignment=args.input_alignment, head_reads_motion=args.head_reads_motion,
        motion_lr_factor=args.motion_lr_factor,
        grad_clip=args.grad_clip,
        seed=args.seed, init_from=args.init_from, resume=args.resume, max_minutes=args.max_minutes,
        checkpoint_minutes=args.checkpoint_minutes, val_mc_samples=args.val_mc_samples,
        val_max_pairs=args.val_max_pairs, best_metric=args.best_metric, device=args.device,
        backend=args.backend, threads=args.threads, progress=not args.no_progress,
        log_every=args.log_every, exclude_environments=tuple(args.exclude_environment))


def run(args: argparse.Namespace) -> int:
    from dbicp_ros.training.trainer import STATE_FINISHED, launch_training

    summary, is_main = launch_training(settings_from_args(args), args.nproc)
    if is_main:
        print(json.dumps(summary, indent=2))
    return EXIT_OK if summary["state"] == STATE_FINISHED else EXIT_STOPPED


def main(argv: list[str] | None = None) -> int:
    """`python -m dbicp_ros.commands.train` (what torchrun runs on every rank)."""
    parser = argparse.ArgumentParser(prog="dbicp train", description=__doc__.splitlines()[0],
                                     formatter_class=HelpFormatter)
    add_arguments(parser)
    return run_command(run, parser.parse_args(argv), "dbicp train")


if __name__ == "__main__":
    code = main()
    # Every torchrun rank ends here: skip the interpreter's teardown, which can race gloo's
    # threads and abort the process after a finished training (SIGABRT, "terminate called
    # without an active exception"), as the spawned workers do (training.distributed).
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
