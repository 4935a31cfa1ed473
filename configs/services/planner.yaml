# polyhop service planner: the fixed graph, cut + searched on every new input.
rate_hz: 10.0                 # state-driven replans at most this often (obstacles/goal: at once)
planner_config: configs/planner/default.yaml   # graph and cut settings (repo-relative path)
# objective=length: the stack drives the graph path on its own clock. At the re-timed plans'
# speeds the hopper, one hop late after a sudden start or reversal, left the 0.07 m tube under
# load (0.077 m after a new goal behind it); the tube is to be re-characterised for such starts
planner_overrides: [objective=length]   # edits of that file, e.g. ["graph.n_nodes=1500"]
state_timeout_s: 0.5          # no plan from a state older than this
obstacles_timeout_s: 2.0      # no plan with obstacles older than this
replan_on_state: true
start_from: reference         # reference: continue the last path (stitching) while the robot is in its
                              # tube box around it (robot config); state: from the measurement
reference_timeout_s: 0.5      # an older reference is not stitched onto
start_vmax_fraction: 1.0      # clip the start velocity into the planner's vmax (the graph takes starts at vmax)
republish_s: 0.5              # republish the current answer at least this often
lead_s: 0.4                   # (reference only) the new path keeps the tracked motion this long (0: off)
rest_hold_s: 0.3               # a path from rest holds still this long first (it is late at control by planning + MPC + bus)
