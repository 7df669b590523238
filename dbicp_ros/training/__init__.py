"""Training, fine-tuning and export tooling of the covariance network.

    data.py        PairDataset: registrations of ICP-error data sets as torch tensors
    trainer.py     TrainSettings, prepare_run, train (loop, validation, checkpoints, resume)
    distributed.py torch.distributed set-up (torchrun or spawned processes), collectives
    predict.py     MC-dropout predictions over many pairs (validation, dbicp evaluate)
    export.py      export_checkpoint (`dbicp export`): a checkpoint to an exported model,
                   optionally calibrated on validation data (fit_calibration)
    runlog.py      metrics.jsonl, loss_curve.png, summary.json
    progress.py    progress bars
"""
