# Large forests (20 x 20 m, 500 obstacles): 1.4 s edges, so that the largest rest-to-rest step
# (min(vmax T / 2, amax T^2 / 6) = 0.28 m with the characterised limits) lets a ~0.27 m rest
# grid cover the field, plus one sampled moving state per m^2: about 5700 nodes, 47k edges.
graph:
  segment_duration_s: 1.4
  seed: 0
  density_per_m2: 1.0
  rest_grid: true
polytope: robot
cut_method: exact
backend: numpy
