# Recipe of models/realtime.pt, the paper-faithful baseline, from scratch:
#   python scripts/reproduce_model.py scripts/recipes/realtime.yaml --work DIR [--out models/realtime.pt]
# Two stages of the `realtime` network on simulated HDL-64E drives (the second on three more
# drives per world), exported with its calibration on the validation set.
name: realtime
description: >
  Covariance network `realtime` (the paper's topology, MC dropout from the regression layer
  on), reading the pair through ICP's estimate T_hat, for ICP with normals from 10 neighbours
  (icp.normal_neighbours 10); simulated data only: an HDL-64E on a car through street,
  corridor, plain and forest worlds, the realtime preset's initial guesses.
notes: >
  Every data set is built with the current simulator and builder. The shipped weights were
  trained on sets built at an older commit, before the simulated car rode on wheels and a
  suspension: the plain and forest drives differ now (street and corridor are the same), so
  the weights and calibration will differ in detail. Stage 1 was planned for 20 epochs; the
  record trained 6 and started stage 2 from the best, the 4th, so stage 1 runs 4 epochs here.
  Stage 2 was planned for 3 epochs and the record's run stopped after 2 (the best was the
  2nd); it runs 2 here. Identical weights would also need the same torch build and CPU as
  the record (torch 2.13.0+cpu, 2-core x86).

datasets:
  # The realtime preset: the mixture of the constant-velocity prior and 30 % paper guesses,
  # 4 per pair, and its ICP chain, the node's settings with normals from 10 neighbours.
  hdl64:
    options:
      preset: realtime
      sim-world: [street, corridor, plain, forest]
      sim-sensor: hdl64
      sim-scans: 200
      workers: 2
    sets:
      train: {sim-seed: 100, sim-sequences: 5, seed: 0}   # five drives per world
      train2: {sim-seed: 105, sim-sequences: 3, seed: 3}  # three more, for stage 2
      val: {sim-seed: 900, seed: 1}                       # checkpoint choice and calibration
      test: {sim-seed: 950, seed: 2}                      # evaluation only
  # The shared real sets (../shared/data, not part of this repository; evaluation only, never
  # trained or calibrated on), through this model's ICP chain: nuScenes with the preset's
  # mixture, 8 guesses per pair; the Livox Avia with the paper's protocol, 2 guesses per pair.
  # Skipped when absent.
  real:
    options: {preset: realtime, workers: 2}
    sets:
      nuscenes: {source: ../shared/data/nuscenes_lidartop_39, environment: nuscenes, guesses: 8, seed: 12}
      livox: {source: ../shared/data/livox_avia_hku_mb_457, environment: livox,
              strategy: paper, guesses: 2, seed: 21}

defaults:
  train: {batch-size: 8, val-max-pairs: 400, val-mc-samples: 8, threads: 1, checkpoint-minutes: 10,
          no-progress: true}
  evaluate: {mc-samples: 20, mean-corrected: true, threads: 1, no-progress: true}

stages:
  - name: stage1                           # from scratch; one process
    parent: scratch
    data: [hdl64/train]
    val: hdl64/val
    icp: {normal_neighbours: 10}
    config: realtime
    epochs: 4
    lr: 1.0e-3
    lr-decay: 0.9
  - name: stage2                           # eight drives per world; two processes
    parent: stage1
    data: [hdl64/train, hdl64/train2]
    val: hdl64/val
    icp: {normal_neighbours: 10}
    epochs: 2
    lr: 5.0e-4
    lr-decay: 0.7
    nproc: 2

export:
  calibrate-on: [hdl64/val]

evaluate:
  - {name: test, data: hdl64/test, trajectories: true}
  - {name: nuscenes, data: real/nuscenes}
  - {name: nuscenes_converged, data: real/nuscenes, max-rotation-error-deg: 2}
  - {name: livox, data: real/livox}
  - {name: livox_converged, data: real/livox, max-rotation-error-deg: 2}
