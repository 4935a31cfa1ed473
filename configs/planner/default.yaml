# Planner defaults for fields up to ~10 x 10 m: a rest-state grid plus sampled moving states.
# The rest grid's spacing follows the largest rest-to-rest step, amax * T^2 / 6; with the
# characterised ARCHER limits (amax ~1.6 m/s^2) the paper's T = 0.5 s would need a 6.5 cm grid,
# so the default edge lasts 0.8 s (a 17 cm grid). Both are multiples of the MPC's dt = 0.1 s.
graph:
  segment_duration_s: 0.8
  seed: 0
  density_per_m2: 4.0          # sampled moving nodes per m^2, on top of the rest grid
  rest_grid: true
  rest_grid_spacing_m: null    # null: 0.98 x the largest rest-to-rest step
polytope: robot                # robot: Theorem 1 rows from configs/robots; paper: authors' rows
cut_method: exact              # exact (separating axes) | paper (3-stage heuristic + Cut-QP)
backend: numpy                 # numpy | torch
