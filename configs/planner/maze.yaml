# The paper's maze (0.4 m cells, 0.05 m walls): a rest grid whose spacing divides the cell size
# and whose points include the cell centres, so the corridor centre lines (the only free band
# once walls are inflated by the margin) carry nodes and edges.
graph:
  segment_duration_s: 0.8
  seed: 0
  density_per_m2: 0.0
  rest_grid: true
  rest_grid_period_m: 0.4
  rest_grid_origin_m: [0.2, 0.2]
polytope: robot
cut_method: exact
backend: numpy
