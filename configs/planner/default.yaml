# Planner defaults: the paper's 0.5 s edges on a rest-state grid plus sampled moving states.
# Fits fields up to ~10 x 10 m (the rest grid spacing is set by amax * T^2 / 6).
graph:
  segment_duration_s: 0.5
  seed: 0
  density_per_m2: 4.0          # sampled moving nodes per m^2, on top of the rest grid
  rest_grid: true
  rest_grid_spacing_m: null    # null: 0.98 x the largest rest-to-rest step
polytope: robot                # robot: Theorem 1 rows from configs/robots; paper: authors' rows
cut_method: exact              # exact (separating axes) | paper (3-stage heuristic + Cut-QP)
backend: numpy                 # numpy | torch
