# The paper's maze (0.4 m cells, 0.05 m walls): a rest grid aligned with the cell centres
# (spacing cell/3) so the corridor centre lines, the only free band after the 0.1 m margin,
# carry nodes. 0.6 s edges reach 0.186 m from rest (amax T^2/6 with amax 3.1).
graph:
  segment_duration_s: 0.6
  seed: 0
  density_per_m2: 0.0
  rest_grid: true
  rest_grid_spacing_m: 0.13333333333333333
  rest_grid_origin_m: [0.2, 0.2]
polytope: robot
cut_method: exact
backend: numpy
