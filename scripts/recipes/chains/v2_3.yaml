# The ICP chain of models/v2_3.pt (`dbicp dataset --config`, ICPConfig.from_yaml): the node's
# defaults before the fine pass, normals from 30 neighbours and one pass of correspondences
# within 1 m. scripts/recipes/v2_4.yaml builds the v2.3 sets (nn30) with it.
icp:
  min_range: 1.0
  max_range: 100.0
  num_samples: 2048
  normal_neighbours: 30
  normal_max_radius: .inf
  max_correspondence_distance: 1.0
  fine_correspondence_distance: 0.0
  max_iterations: 50
  relative_fitness: 1.0e-6
  relative_rmse: 1.0e-6
  min_correspondences: 50
  sensor_noise_std: 0.02
  seed: 0
