# Large forests (20 x 20 m, 500 obstacles): 1 s edges reach 0.5 m from rest, so a
# 5000-node graph (a 0.34 m rest grid + sampled moving states, ~45k edges) covers the field.
graph:
  segment_duration_s: 1.0
  seed: 0
  n_nodes: 5000
  rest_grid: true
  rest_grid_spacing_m: 0.34
polytope: robot
cut_method: exact
backend: numpy
