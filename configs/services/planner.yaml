# polyhop service planner: the fixed graph, cut + searched on every new input.
rate_hz: 10.0                 # state-driven replans (replan_on_state) at most this often (obstacles/goal: at once)
planner_config: configs/planner/default.yaml   # graph and cut settings (a shipped configs/... file)
# objective=weighted: the stack drives the re-timed plan (time + length); objective=length
# drives the graph path on its own clock (about 1.4x slower to the goal on the small scenarios)
planner_overrides: [objective=weighted]   # edits of that file, e.g. ["graph.n_nodes=1500"]
state_timeout_s: 0.5          # no plan from a state older than this
obstacles_timeout_s: 2.0      # no plan with obstacles older than this
replan_on_state: off_track     # new states replan only when the robot left its tube (always | off_track | never)
start_from: reference         # reference: continue the last path (stitching) while the robot is in its
                              # tube box around it (robot config); state: from the measurement
reference_timeout_s: 0.5      # an older reference is not stitched onto
start_vmax_fraction: 1.0      # clip the start velocity into the planner's vmax (the graph takes starts at vmax)
republish_s: 0.5              # republish the current answer at least this often
lead_s: 0.4                   # (reference only) the new path keeps the tracked motion this long (0: off)
rest_hold_s: 0.3               # a path from rest holds still this long first (it is late at control by planning + MPC + bus)
