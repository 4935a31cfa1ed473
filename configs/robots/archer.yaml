# ARCHER-like 3D hopper (DESIGN §3): what the planner and the tracker need to know.
# The reference limits the planner enforces are *derived* from these numbers (polyhop.robot):
#   vmax = vmax_state_mps - tube.velocity_mps
#   amax = (tilt_max_rad - kp * tube.position_m - kv * tube.velocity_mps) / kff
#   margin = body.radius_m + tube.position_m
# With the values below: vmax 1.0 m/s, amax 3.1 m/s^2, margin 0.10 m.
# The tube is provisional until `polyhop sim characterize` measures it on the MuJoCo model.
name: archer
reduced_order:
  relative_degree: 2           # double integrator: position output, curves of degree 3
  vmax_state_mps: 1.2          # |v_x|, |v_y| bound on the robot's CoM velocity (X_d)
tube:                          # tracking invariant E (box half-widths per axis)
  position_m: 0.05
  velocity_mps: 0.2
tracker:                       # Raibert-style k = K_fb (Π(x) - x_d) + K_ff u_d -> desired tilt
  kp_rad_per_m: 0.2            # K_fb position gain
  kv_rad_per_mps: 0.4          # K_fb velocity gain
  kff_rad_per_mps2: 0.1        # K_ff feed-forward on the reference acceleration (≈ 1/g)
  tilt_max_rad: 0.4            # U: the tilt command the attitude loop accepts (hardware clip)
body:
  radius_m: 0.05               # torso collision cylinder radius
  height_m: 0.10               # torso collision cylinder height
