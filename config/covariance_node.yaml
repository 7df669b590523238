# dbicp_ros covariance_node parameters (defaults). Units: metres, radians, seconds.
#   covariance_node --ros-args --params-file config/covariance_node.yaml
#   ros2 launch dbicp_ros covariance_node.launch.py
# Every parameter, its unit, bounds and meaning: docs/node.md (generated from
# dbicp_ros/settings.py, which declares them; test/test_settings.py checks that this file
# holds exactly those parameters with their defaults). Offline tools read this file with
# dbicp_ros.settings.load_settings, and its `icp` section with ICPConfig.from_yaml, so the
# node and the tools register scans with the same settings.
covariance_node:
  ros__parameters:
    # Topics (`~` = the node's name: /covariance_node/odom).
    points_topic: points
    odom_topic: ~/odom
    pose_topic: ~/pose
    diagnostics_topic: /diagnostics
    # Subscription of the scans: best_effort matches every LiDAR driver (sensor-data QoS);
    # reliable only works with a reliable publisher. depth in messages.
    points_qos:
      reliability: best_effort
      depth: 5

    # Frames (REP 105): odom is the pose of base_frame at the first scan.
    odom_frame: odom
    base_frame: base_link
    # Fixed extrinsic T_base_sensor: the sensor frame's pose in base_frame
    # (URDF joint origin: xyz [m], rpy [rad], R = Rz(yaw) Ry(pitch) Rx(roll)).
    base_to_sensor:
      xyz: [0.0, 0.0, 0.0]
      rpy: [0.0, 0.0, 0.0]

    # Scans with fewer finite points are dropped.
    min_points: 100
    # Pose covariance compounding: 2 or 4 (Barfoot and Furgale 2014, 4th order).
    compounding_order: 4
    # Threads of each OpenMP and BLAS pool (pykdtree's queries, numpy's OpenBLAS) in the
    # odometry's threads; 0: the libraries' defaults (docs/node.md "Threads").
    library_threads: 1

    # Covariance of each registration xi = [rho; phi]: auto | model | hessian | censi | constant.
    # auto (resolved at start, reported in /diagnostics): model when the file named by
    # model_path exists, else hessian. model: the learned network, verified against the
    # sha256 in manifest.json beside it; its ICP settings must equal the icp section below.
    # censi uses icp.sensor_noise_std as the point noise.
    covariance_source: auto
    # constant: standard deviations of [rho; phi] [m, m, m, rad, rad, rad].
    constant_covariance_std: [0.02, 0.02, 0.02, 0.002, 0.002, 0.002]
    # model: exported network file (relative: share/dbicp_ros/models of the installed
    # package, else the source tree's models/), Monte-Carlo dropout passes per scan
    # (combined as in docs/architecture.md, "MC-dropout covariance"), torch CPU threads, and the optional
    # correction T_hat exp(predicted mean of xi) (beyond the paper; off by default).
    # v2_4.pt: the default model, trained for this icp section (normals from 30 neighbours,
    # the fine pass; models/v2_4.md); it reads the pair through the initial guess, so it
    # predicts beside ICP. realtime.pt: the paper-faithful baseline (models/realtime.md),
    # trained with icp.normal_neighbours 10 and one pass and run only with them (the node
    # refuses a model under other icp.* settings than its training data's). v2_4.pt carries a
    # second calibration, for deskewed sweeps, used with deskew.mode field, azimuth or upstream.
    model_path: v2_4.pt
    mc_samples: 20
    model_threads: 1
    model_mean_correction: false
    # What runs the model: auto (an AOTInductor artefact `dbicp compile-model` built on this
    # machine for this model, N, torch and CPU when it passes its check, else compiled),
    # aot (that artefact or exit 2), compiled, file.
    model_runtime: auto
    # Where a model read through ICP's initial guess predicts while ICP runs: process (a
    # child process of its own, free of Python's interpreter lock) or thread.
    model_worker: process


    # What the node reports: the INFO status line [s] and the input window of /diagnostics [s].
    status_period_s: 10.0
    input_window_s: 10.0
    # Out-of-distribution alarm [fraction]: WARN on /diagnostics when the learned model's
    # epistemic share of the covariance trace exceeds it (1 disables; the default is measured
    # in docs/node.md, "Epistemic share").
    epistemic_share_warn: 0.45

    # The ICP chain (dbicp_ros.registration.ICPConfig): range crop [m], random sampling,
    # normals from the nearest neighbours of the full cropped cloud, point-to-plane ICP.
    icp:
      min_range: 1.0
      max_range: 100.0
      num_samples: 2048
      normal_neighbours: 30       # the paper used 10; with 30 the chain drifts less (docs/results.md)
      normal_max_radius: .inf     # [m] neighbours farther away are not used for a normal
      max_correspondence_distance: 1.0
      fine_correspondence_distance: 0.5  # [m] a second pass refines within this distance (0: off)
      fine_kernel_scale: 0.0   # [m] Geman-McClure scale of a robust pass after the fine pass (0: off)
      fine_kernel_max_change: [0.05, 0.0087]  # [m, rad] the robust pass may move the result this far
      max_iterations: 50
      relative_fitness: 1.0e-6
      relative_rmse: 1.0e-6
      min_correspondences: 50     # fewer make the registration fail (scan dropped)
      sensor_noise_std: 0.02      # [m] point noise of the censi covariance
      seed: 0

    # Recovery rules (dbicp_ros.odometry.OdometryLimits, docs/node.md "Recovery"): time
    # jumps back reset the odometry, gaps are not extrapolated, diverged registrations are
    # dropped and the reference re-anchored.
    limits:
      time_jump_back_s: 0.5       # [s] a larger step back in the stamps resets the odometry
      gap_periods: 3.0            # pairs more than this many input periods apart are gaps
      max_gap_s: .inf             # [s] and pairs farther apart than this, whatever the period
      min_fitness: 0.2            # registrations matching less of the reading diverged
      max_inlier_rmse: 0.5        # [m]
      max_speed: 40.0             # [m/s]
      max_angular_speed: 4.0      # [rad/s]
      reject_unconverged: true    # ran to icp.max_iterations without converging: diverged

    # A second hypothesis (dbicp_ros.registration.hypotheses): a registration that fits worse
    # than the recent ones is registered again from the identity and coarse-to-fine, and the
    # best is kept (ranked by fitness - rmse_weight * inlier RMSE); when the best still fits
    # worse, the yaw sweep tries the prior turned about base_link's z axis.
    hypotheses:
      enabled: true
      history: 20                 # recent registrations judged against
      min_history: 5              # until this many are known, every pair is tried again
      suspect_fitness_ratio: 0.92 # fitness below this times the recent median: suspect
      suspect_rmse_ratio: 1.3     # inlier RMSE above this times the recent median: suspect
      coarse_factor: 3.0          # the coarse pass matches within this times the correspondence distance
      rmse_weight: 2.0            # [1/m]
      yaw_steps: 2                # yaw sweep: +-1 and +-2 steps (0: no sweep)
      yaw_step_deg: 15.0          # [deg] between the sweep's starts
      yaw_spread_factor: 3.0      # turns up to this times the prior's recent RMS rotation error (and limits.max_angular_speed x dt)

    # The covariance that knows how ICP ended (dbicp_ros.covariance.outcome): the probability
    # that a registration failed, from its statistics against the recent ones (a logistic
    # model fitted in simulation, `dbicp fit-outcome`), grows the published covariance by
    # that share of the failure covariance (the prior's recent spread, grown, and a floor);
    # when every hypothesis diverged the prior's motion is published with the failure covariance.
    outcome:
      enabled: true
      bias: -4.2287
      weights: [-23.7759, -1.4025, 0.3836]  # log fitness ratio, log RMSE ratio, hypothesis disagreement
      prior_spread_factor: [1.4786, 0.8366]  # [translation, rotation], dbicp fit-outcome on simulated drives
      failure_floor_std: [0.1, 0.1, 0.05, 0.01, 0.01, 0.02]  # [m, m, m, rad, rad, rad]
      spread_history: 20          # recent registrations whose prior errors make the spread

    # Constant-velocity deskewing before sampling (dbicp_ros.registration.deskew, docs/node.md
    # "Deskewing"). Off by default: the default model was trained on scans not deskewed.
    # upstream: the sweeps arrive motion-compensated (LIO key frames, a deskewing
    # driver), nothing to do here. With field, azimuth or upstream the model uses its
    # calibration for deskewed sweeps (docs/node.md "Deskewing").
    # Drivers: Ouster t/ns/stamp, Velodyne time/s/stamp, Hesai timestamp/s/absolute,
    # Livox offset_time/ns/stamp; the simulator writes time/s/stamp.
    deskew:
      mode: none                  # none (off) | field (per-point time field) | azimuth | upstream
      time_field: time            # PointCloud2 field of the per-point times (mode field)
      time_unit: s                # s | ms | us | ns
      time_reference: stamp       # stamp (offsets from header.stamp) | absolute
      scan_period: 0.1            # [s] one revolution (mode azimuth)
      stamp_azimuth: 0.0          # [rad] azimuth the head faces at header.stamp (mode azimuth)
      stamp_fraction: 0.5         # part of the sweep fired before header.stamp (mode azimuth)

    # CPUs of the processing thread and of its workers (deferred normals, the model's grouping
    # beside ICP), docs/node.md "CPU affinity". -1: the operating system places them. On a
    # computer whose two cores run this node, processing 0 and workers 1 keep a worker off
    # ICP's core (measured in docs/benchmarks.md, fifth round).
    cpu_affinity:
      processing: -1
      workers: -1

    # Topics to look at the odometry live (rviz2: config/covariance_node.rviz; Foxglove:
    # config/foxglove_layout.json), each off by default and free while off: the path
    # (the newest path_max_poses poses), the registered scan in odom, the 95% position
    # ellipsoid as a visualization_msgs/Marker, and odom -> base_link on /tf (needs
    # tf2_msgs, from a ROS installation; leave it off when an EKF publishes that transform).
    publish_path: false
    path_topic: ~/path
    path_max_poses: 1000
    publish_registered_scan: false
    registered_scan_topic: ~/registered_scan
    publish_covariance_marker: false
    covariance_marker_topic: ~/pose_covariance
    publish_tf: false

    # A name that is not a parameter (a typo) or a parameter file without this node's
    # section: false warns and ignores it, true stops the node and `dbicp replay` (exit 2).
    strict_parameters: false
