# polyhop service planner for configs/scenarios/maze-small.yaml (1 m cells): the maze planner
# (rest grid aligned with the cell centres) with 1.5 s edges and sampled moving states.
rate_hz: 10.0
planner_config: configs/planner/maze.yaml
# objective: see configs/services/planner.yaml
planner_overrides: [objective=weighted, graph.segment_duration_s=1.5, graph.rest_grid_period_m=1.0,
                    "graph.rest_grid_origin_m=[0.5, 0.5]", graph.density_per_m2=150]
state_timeout_s: 0.5
obstacles_timeout_s: 2.0
replan_on_state: off_track     # new states replan only when the robot left its tube (always | off_track | never)
start_from: reference         # reference: continue the last path (stitching) while the robot is in its
                              # tube box around it (robot config); state: from the measurement
reference_timeout_s: 0.5
start_vmax_fraction: 1.0
republish_s: 0.5
lead_s: 0.4                   # (reference only) the new path keeps the tracked motion this long (0: off)
rest_hold_s: 0.3               # a path from rest holds still this long first (it is late at control by planning + MPC + bus)
