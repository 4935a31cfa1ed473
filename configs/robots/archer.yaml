# ARCHER-like 3D hopper: what the planner and the tracker need to know.
# The reference limits the planner enforces are *derived* from these numbers (polyhop.robot):
#   vmax = vmax_state_mps - tube.velocity_mps
#   amax = (tilt_max_rad - kp * tube.position_m - kv * tube.velocity_mps - kvff * vmax) / kff
#   margin = body cover + tube.position_m, body cover = the farthest horizontal reach of the
#            torso, wheels, leg and foot tilted by tube.tilt_rad (polyhop.robot; ARCHER: the
#            foot, leg.length_m * sin(tube.tilt_rad) + leg.foot_radius_m)
# With the values below: vmax 0.40 m/s, amax 1.64 m/s^2, margin 0.179 m (0.109 + 0.07).
# The tube is the one `polyhop sim characterize` measured on our MuJoCo model at these limits
# (docs/benchmarks.md, "Control"), with a little room; tests/sim/test_hop_and_track.py
# (test_configured_tube_contains_the_measured_one) checks that it still contains it.
name: archer
reduced_order:
  relative_degree: 2           # double integrator: position output, curves of degree 3
  vmax_state_mps: 0.8          # |v_x|, |v_y| bound on the robot's CoM velocity (X_d)
tube:                          # tracking invariant E (box half-widths per axis)
  position_m: 0.07             # measured 0.042 at the limits
  velocity_mps: 0.4            # measured 0.29: a hop changes velocity in ~60 ms steps
  tilt_rad: 0.25               # largest torso tilt: measured 0.21 (the tracker clips commands at 0.30)
tracker:                       # Raibert-style k = K_fb (Π(x) - x_d) + K_ff u_d -> desired tilt
  kp_rad_per_m: 0.2            # K_fb position gain
  kv_rad_per_mps: 0.25         # K_fb velocity gain (≈ 1/(g T_hop): deadbeat per hop)
  kff_rad_per_mps2: 0.1        # K_ff feed-forward on the reference acceleration (≈ 1/g)
  tilt_max_rad: 0.30           # U: the tilt command the attitude loop accepts (clip)
  kvff_rad_per_mps: 0.055      # neutral-point lean-back per m/s of reference velocity
  preview_s: 0.1               # u_d read this far ahead (a lean acts at the next stance)
  ff_window_s: 0.4             # ... and averaged over about one hop
body:
  radius_m: 0.05               # torso collision cylinder radius
  height_m: 0.10               # torso collision cylinder height
wheels:                        # three reaction wheels (spin axes along their centres)
  centres_m: [[0.0776, 0.0, 0.0547], [-0.0388, 0.0672, 0.0548], [-0.0388, -0.0672, 0.0548]]
  torque_max_nm: 2.1           # per wheel (sim; hardware 1.5)
  speed_max_radps: 600.0       # no torque that spins a wheel faster
leg:                           # prismatic spring "knee" with a foot motor in parallel
  length_m: 0.36               # torso centre to foot centre, leg extended
  foot_radius_m: 0.02
  stroke_m: 0.10
  spring_n_per_m: 11732.0
  force_max_n: 400.0           # foot motor, positive compresses the spring
attitude:                      # flight: torque = -kp log(q_d^-1 q) - kd omega (torso frame)
  kp_nm_per_rad: [60.0, 60.0, 20.0]   # roll, pitch, yaw
  kd_nms_per_rad: [4.0, 4.0, 2.0]
  yaw_d_rad: 0.0
  active_in_stance: false      # paper: attitude PD off in stance
  stance_wheel_damping_nms_per_rad: 0.1   # stance: bleed wheel momentum into the ground
hop:                           # leg controller: hold a preload in flight, release at touchdown
  apex_target_m: 0.45          # torso apex height
  preload_m: 0.012             # initial spring preload (adapted once per hop)
  preload_min_m: 0.0
  preload_max_m: 0.04
  apex_gain: 0.05              # preload change per metre of apex error
  retract_s: 0.05              # ramp time of the preload after liftoff
  foot_kp_n_per_m: 4000.0      # flight PD on the compression (plus spring feed-forward)
  foot_kd_ns_per_m: 60.0
  touchdown_excess_m: 0.002    # compression above set point ...
  touchdown_rate_mps: 0.2      # ... and compression rate that mean touchdown
  liftoff_compression_m: 0.0015
  min_flight_s: 0.05
  min_stance_s: 0.02
control:
  rate_hz: 1000.0              # state in, command out
  spin_s: 0.0004               # real time: busy-wait this long before each tick (jitter)
sim:                           # MuJoCo stand-in (ARCHER's masses and inertias)
  timestep_s: 0.001
  torso_mass_kg: 4.55
  torso_inertia_kgm2: [0.04131, 0.04093, 0.02210]
  wheel_mass_kg: 0.32
  wheel_spin_inertia_kgm2: 0.00111
  wheel_transverse_inertia_kgm2: 0.00056
  foot_mass_kg: 0.4
  leg_damping_ns_per_m: 2.0
  friction: 1.0
  initial_height_m: 0.45       # the robot is dropped from rest at reset
  obstacle_height_m: 0.3
mpc:                           # refinement MPC (paper §III-D; polyhop.planning.mpc, .receding)
  horizon_steps: 50            # N
  dt_s: 0.1                    # step; the graph's segment durations are multiples of it
  tracking_position_weight: 1.0    # Q on |p_k - r_k|^2 (1/m^2)
  tracking_velocity_weight: 0.1    # Q on |v_k - r_k|^2 (s^2/m^2)
  path_length_weight: 100.0        # W on |p_{k+1} - p_k|^2 (1/m^2): dominant, shortens the path
  input_weight: 0.01               # R on the step's integral of |u|^2 (s^3/m^2)
  terminal_weight: 10.0            # V on |x_N - r_N|^2 (x_N = r_N is also imposed)
  sqp_iterations: 1            # QP solves per step, each re-linearising the separating lines
  max_iter: 25                 # OSQP iterations per solve (one chunk of 25: resuming bought 0.03 %)
  time_limit_s: 0.0            # OSQP wall-clock limit per chunk (0: none)
  eps_abs: 1.0e-4
  eps_rel: 1.0e-3
  rho: 0.3                     # OSQP's ADMM step: 0.1 left 9-13 % of iterates outside (fallbacks)
  max_lines_per_step: 6        # separating-line slots per step (QP structures for 2, 4, 6)
  near_m: 0.3                  # trust box per solve; every obstacle within it gets a line
  refine_stride_steps: 10      # whole-plan refinement: steps kept per receding solve
  refine_max_iter: 500         # whole-plan refinement (offline): OSQP iterations per solve
  refine_sqp_iterations: 2     # whole-plan refinement: QP solves per receding solve
