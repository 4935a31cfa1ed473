# polyhop service sim in replay mode: the MuJoCo hopper at the robot end of the link only;
# the obstacles come from perception of the recorded video (ground truth stays in robot.npz).
rate_hz: 1000.0               # wall-clock ticks per second (real time with steps_per_tick 1)
steps_per_tick: 1
link:                         # the robot end of the UDP link (mirrors control.yaml's link)
  bind_host: 127.0.0.1
  robot_port: 47001           # commands arrive here
  controller_host: 127.0.0.1
  controller_port: 47002      # states go here
  key_file: null              # the controller's link key (polyhop up makes one per run)
watchdog_s: 0.05              # no command for this long (sim time): the safe command
sync: lockstep                # lockstep: wait for the command of each state (never faster than
                              # real time); realtime: step every tick like the real robot
obstacles_hz: 10.0            # (not published in replay: perception reports the obstacles)
publish_obstacles: false      # replay mode: the robot end only
truth_hz: 200.0               # robot.npz sampling rate
goal_tolerance_m: 0.15
jitter_m: 0.0                 # > 0: nudge a far obstacle before each publication (benchmarks)
camera_hz: 0.0                # > 0: publish the overhead camera on `camera` (perception in sim)
camera_format: jpeg           # jpeg | rgb8
jpeg_quality: 90
moves: []                     # scripted obstacle motion, e.g.
#  - {t_s: 5.0, onto_path_ahead_m: 1.0}          # nearest obstacle onto the current path
#  - {t_s: 8.0, index: 3, xy_m: [2.0, 1.5], yaw_rad: 0.3}
