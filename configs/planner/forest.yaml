# Large forests (20 x 20 m, 500 obstacles): 1 s edges, a rest grid at 0.98 x the largest
# rest-to-rest step (~0.26 m with the characterised limits) plus one sampled moving state per
# m^2: about 6000 nodes and 50k edges.
graph:
  segment_duration_s: 1.0
  seed: 0
  density_per_m2: 1.0
  rest_grid: true
polytope: robot
cut_method: exact
backend: numpy
