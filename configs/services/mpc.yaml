# polyhop service mpc: receding-horizon refinement of the graph path.
rate_hz: 100.0                # reference publication rate (paper: 100-200 Hz)
driver: mpc                   # mpc (a configuration error if it cannot be built) | graph (follow the graph path unrefined: degraded)
state_timeout_s: 0.5          # no fresh state: nothing is published (control's expiry acts)
obstacles_timeout_s: 2.0      # older obstacles: a certified stop is published instead
reference_expiry_s: 0.5       # control brakes along a reference this long after its state
stop_step_s: 0.1              # braking points of a certified stop, this far apart
tube_check: true              # robot outside its tube: counted, resync (next path adopted at once)
stop_tube_scale: 2.0          # ... and beyond this many tubes: a stop from the measured state
max_segments: 400
graph_first: true            # publish a new graph path at once, then the MPC refinement
# Which graph path is followed (issue #5; deploy/mpc_service.py docstring): a new path with new
# obstacles or goal, or one starting off the reference (planner resync), replaces the current
# one at once; one that only continues it (the planner's 10 Hz stitched replans) at most every
# path_refresh_s (null: never; each switch changes the near future the tracker previews).
path_refresh_s: null
continue_tol_m: 0.01          # "continues": start within this of the reference (position) ...
continue_tol_mps: 0.1         # ... and velocity, per axis, at the path's t0
settle_s: 1.0                 # a path from rest starts no earlier than this after the first state
rest_tol_mps: 0.05            # start speed (per axis) that counts as at rest
