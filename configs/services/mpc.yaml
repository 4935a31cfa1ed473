# polyhop service mpc: receding-horizon refinement of the graph path.
rate_hz: 100.0                # reference publication rate (paper: 100-200 Hz)
driver: auto                  # auto: polyhop.planning.receding if present, else the graph path
state_timeout_s: 0.5
obstacles_timeout_s: 2.0
hold_duration_s: 1.0
max_segments: 400
graph_first: true            # publish a new graph path at once, then the MPC refinement
