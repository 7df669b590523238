# Recipe of models/v2_4.pt, the default model, from scratch:
#   python scripts/reproduce_model.py scripts/recipes/v2_4.yaml --work DIR [--out models/v2_4.pt]
# Its lineage: the stages of v2, v2.1, v2.2 and v2.3, then v2.4: the same sets rebuilt
# through the node's chain with the fine pass (config/covariance_node.yaml: normals from 30
# neighbours, a second pass within 0.5 m), one fine-tuning stage. Every set is built by
# `dbicp dataset` (options below); every stage by `dbicp train` from the previous stage's
# best.pt; the export calibrates on v2's validation set of the fine-pass chain and a second
# one of the other four car sensors.
name: v2_4
description: >
  Covariance network `fast` (dropout from the regression layer on), reading the pair through
  ICP's initial guess and the pair's motion, for the node's ICP chain (config/covariance_node.yaml:
  normals from 30 neighbours, a fine pass within 0.5 m); simulated data only: eight spinning
  sensors at 10 and 20 Hz, randomised noise and beam layouts, the Livox-class pattern,
  handheld, legged and indoor platforms, heavy-tailed initial guesses.
notes: >
  The record fine-tuned v2.4 from the exported models/v2_3.pt (the weights of v2_3_stage2's
  best.pt; fine-tuning starts uncalibrated either way); this recipe starts it from that
  best.pt. Every data set is built with the current simulator and builder. The shipped weights were
  trained on v2's sets (nn10/* and nn30/* without the layouts) built at an older commit,
  before the simulated car rode on wheels and a suspension: the plain and forest car drives
  differ now (street and corridor are the same), so the weights and calibration will differ
  in detail; the layout sets were built by code that builds them as today's does. Where the
  record started a stage from an exported model file (v2.1 from v2.pt, v2.2's stages from
  v2_1.pt and the first v2_2.pt, v2.3 from v2_2.pt), this recipe starts it from the stage's
  best.pt: the same weights, and fine-tuning starts uncalibrated either way; v2.pt's export
  moved the dropout start from up2 to the regression layer, which v2_1's `dropout-start`
  does here. v2's first stage was planned for 14 epochs and stopped after 7 (best: the
  6th); it runs 7 here. The intermediate models are not exported. Identical weights would
  also need the same torch build and CPU as the record (torch 2.13.0+cpu, 2-core x86).

datasets:
  # v2's sets as v2, v2.1 and v2.2 were trained on them: the v2 preset (mixture of the
  # constant-velocity prior, 25 % paper and 10 % wide guesses, 4 per pair) and its ICP
  # chain, the node's settings with normals from 10 neighbours.
  nn10:
    options: &v2_options
      preset: v2
      sim-world: [street, corridor, plain, forest]
      sim-randomise-noise: true
      workers: 2
    sets: &v2_sets
      val: {sim-sensor: [hdl64, os1_128, hesai_p64, hdl32], sim-scans: 24, sim-seed: 900, seed: 1000}
      # stage 1 of v2: eight spinning sensors at 10 and 20 Hz on a car
      train/hdl64: {sim-sensor: hdl64, sim-rate: [10, 20], sim-scans: 30, sim-seed: 100, seed: 2000}
      train/hdl32: {sim-sensor: hdl32, sim-rate: [10, 20], sim-scans: 30, sim-seed: 110, seed: 2001}
      train/vlp32c: {sim-sensor: vlp32c, sim-rate: [10, 20], sim-scans: 30, sim-seed: 120, seed: 2002}
      train/os1_64: {sim-sensor: os1_64, sim-rate: [10, 20], sim-scans: 30, sim-seed: 130, seed: 2003}
      train/os1_128: {sim-sensor: os1_128, sim-rate: [10, 20], sim-scans: 30, sim-seed: 140, seed: 2004}
      train/os2_64: {sim-sensor: os2_64, sim-rate: [10, 20], sim-scans: 30, sim-seed: 150, seed: 2005}
      train/hesai_xt32: {sim-sensor: hesai_xt32, sim-rate: [10, 20], sim-scans: 30, sim-seed: 160, seed: 2006}
      train/hesai_p64: {sim-sensor: hesai_p64, sim-rate: [10, 20], sim-scans: 30, sim-seed: 170, seed: 2007}
      # stage 2 of v2: the Livox-class pattern, handheld, legged and indoor platforms, more worlds
      train2/livox_handheld: {sim-sensor: livox_avia, sim-world: [street, campus, construction, indoor],
                              sim-platform: handheld, sim-scans: 30, sim-seed: 500, seed: 5000}
      train2/livox_car: {sim-sensor: livox_avia, sim-world: [street, garage], sim-platform: car,
                         sim-scans: 30, sim-seed: 510, seed: 5001}
      train2/os1_indoor: {sim-sensor: os1_64, sim-world: [indoor, garage, stairwell],
                          sim-platform: [handheld, indoor], sim-scans: 30, sim-seed: 520, seed: 5002}
      train2/hesai_legged: {sim-sensor: hesai_xt32, sim-world: [campus, construction], sim-platform: legged,
                            sim-scans: 30, sim-seed: 530, seed: 5003}
      # v2.2's addition: the eight sensors with randomised beam layouts, two drives per world
      layouts/hdl64: {sim-sensor: hdl64, sim-randomise-layout: true, sim-scans: 30, sim-sequences: 2,
                      sim-seed: 500, seed: 5000}
      layouts/hdl32: {sim-sensor: hdl32, sim-randomise-layout: true, sim-scans: 30, sim-sequences: 2,
                      sim-seed: 510, seed: 5001}
      layouts/vlp32c: {sim-sensor: vlp32c, sim-randomise-layout: true, sim-scans: 30, sim-sequences: 2,
                       sim-seed: 520, seed: 5002}
      layouts/os1_64: {sim-sensor: os1_64, sim-randomise-layout: true, sim-scans: 30, sim-sequences: 2,
                       sim-seed: 530, seed: 5003}
      layouts/os1_128: {sim-sensor: os1_128, sim-randomise-layout: true, sim-scans: 30, sim-sequences: 2,
                        sim-seed: 540, seed: 5004}
      layouts/os2_64: {sim-sensor: os2_64, sim-randomise-layout: true, sim-scans: 30, sim-sequences: 2,
                       sim-seed: 550, seed: 5005}
      layouts/hesai_xt32: {sim-sensor: hesai_xt32, sim-randomise-layout: true, sim-scans: 30, sim-sequences: 2,
                           sim-seed: 560, seed: 5006}
      layouts/hesai_p64: {sim-sensor: hesai_p64, sim-randomise-layout: true, sim-scans: 30, sim-sequences: 2,
                          sim-seed: 570, seed: 5007}
  # The same sets through the node's ICP chain of the time (scripts/recipes/chains/v2_3.yaml:
  # normals from 30 neighbours, one pass), which v2.3 was trained and calibrated on.
  nn30:
    options: {<<: *v2_options, config: scripts/recipes/chains/v2_3.yaml}
    sets: *v2_sets
  # The same sets through the node's chain with the fine pass (config/covariance_node.yaml),
  # which v2.4 was trained and calibrated on.
  nn30f:
    options: {<<: *v2_options, config: config/covariance_node.yaml}
    sets:
      <<: *v2_sets
      # v2.4's calibration also reads the other four car sensors (validation seeds)
      val2: {sim-sensor: [os1_64, vlp32c, hesai_xt32, os2_64], sim-scans: 24, sim-seed: 920, seed: 1020}
  # Evaluation only, the node's chain: in distribution (sensors trained on, unseen seeds)
  # and sensors never trained on (wide field-of-view OS0 layouts, the 16-beam VLP-16).
  eval:
    options: {<<: *v2_options, config: config/covariance_node.yaml}
    sets:
      test: {sim-sensor: [os1_64, vlp32c, hesai_xt32, os2_64], sim-scans: 24, sim-seed: 950, seed: 3000}
      heldout: {sim-sensor: [os0_32, os0_64, os0_128, vlp16], sim-scans: 24, sim-seed: 970, seed: 4000}
  # The shared real sets (../shared/data, not part of this repository; evaluation only, never
  # trained or calibrated on): nuScenes with the mixture of the training data, 8 guesses per
  # pair; the Livox Avia with the paper's protocol, 2 guesses per pair. Skipped when absent.
  real:
    options: {config: config/covariance_node.yaml, workers: 2}
    sets:
      nuscenes: {source: ../shared/data/nuscenes_lidartop_39, environment: nuscenes,
                 strategy: mixture, paper-fraction: 0.3, guesses: 8, seed: 12}
      livox: {source: ../shared/data/livox_avia_hku_mb_457, environment: livox,
              strategy: paper, guesses: 2, seed: 21}

defaults:
  train: {batch-size: 8, lr-decay: 0.85, val-max-pairs: 400, val-mc-samples: 8, threads: 1,
          checkpoint-minutes: 5, no-progress: true}
  evaluate: {mc-samples: 20, mean-corrected: true, threads: 1, no-progress: true}

stages:
  - name: v2_stage1                        # from scratch; one process
    parent: scratch
    data: [nn10/train/*]
    val: nn10/val
    icp: {normal_neighbours: 10}
    config: fast
    epochs: 7
    lr: 1.0e-3
    lr-decay: 0.9
  - name: v2_stage2                        # v2.pt is this stage exported with dropout from the regression layer
    parent: v2_stage1
    data: [nn10/train/*, nn10/train2/*]
    val: nn10/val
    icp: {normal_neighbours: 10}
    epochs: 5
    lr: 5.0e-4
  - name: v2_1                             # reads the pair through T_init; two processes from here on
    parent: v2_stage2
    data: [nn10/train/*, nn10/train2/*]
    val: nn10/val
    icp: {normal_neighbours: 10}
    input-alignment: initial_guess
    dropout-start: regression
    epochs: 1
    lr: 5.0e-5
    nproc: 2
  - name: v2_2_stage1                      # the head reads the pair's motion (zero-initialised, 10 x lr)
    parent: v2_1
    data: [nn10/train/*, nn10/train2/*, nn10/layouts/*]
    val: nn10/val
    icp: {normal_neighbours: 10}
    input-alignment: initial_guess
    head-reads-motion: true
    motion-lr-factor: 10
    epochs: 3
    lr: 1.0e-4
    nproc: 2
  - name: v2_2_stage2                      # v2_2.pt
    parent: v2_2_stage1
    data: [nn10/train/*, nn10/train2/*, nn10/layouts/*]
    val: nn10/val
    icp: {normal_neighbours: 10}
    epochs: 3
    lr: 5.0e-5
    nproc: 2
  - name: v2_3_stage1                      # the node's chain: normals from 30 neighbours
    parent: v2_2_stage2
    data: [nn30/train/*, nn30/train2/*, nn30/layouts/*]
    val: nn30/val
    icp: {normal_neighbours: 30}
    epochs: 4
    lr: 5.0e-5
    nproc: 2
  - name: v2_3_stage2                      # v2_3.pt (not exported here)
    parent: v2_3_stage1
    data: [nn30/train/*, nn30/train2/*, nn30/layouts/*]
    val: nn30/val
    icp: {normal_neighbours: 30}
    epochs: 3
    lr: 3.0e-5
    nproc: 2
  - name: v2_4                             # v2_4.pt: the node's chain with the fine pass
    parent: v2_3_stage2
    data: [nn30f/train/*, nn30f/train2/*, nn30f/layouts/*]
    val: nn30f/val
    icp: {normal_neighbours: 30, fine_correspondence_distance: 0.5}
    epochs: 3
    lr: 5.0e-5
    nproc: 2

export:
  calibrate-on: [nn30f/val, nn30f/val2]
  dropout-start: regression

evaluate:
  - {name: test, data: eval/test, trajectories: true}
  - {name: heldout, data: eval/heldout, trajectories: true}
  - {name: nuscenes, data: real/nuscenes}
  - {name: nuscenes_converged, data: real/nuscenes, max-rotation-error-deg: 2}
  - {name: livox, data: real/livox}
  - {name: livox_converged, data: real/livox, max-rotation-error-deg: 2}
