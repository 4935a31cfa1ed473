# polyhop service perception: overhead camera -> obstacles (docs/perception.md).
rate_hz: 30.0                  # loop rate: at most this many frames per second
perception_config: configs/perception/default.yaml   # camera, segmenter, calibration
perception_overrides: []       # edits of that file, e.g. ["calibration=calib.yaml", "camera.index=1"]
exit_at_end: true              # a video or folder source that ends stops the service
log_obstacles: true            # with --run-dir: obstacles_perception.jsonl
robot_mask: auto               # drop the robot itself from the obstacles: auto = hardware mode only
state_timeout_s: 0.2           # (robot mask) an older control state does not locate the robot
camera_latency_s: 0.0          # (robot mask) exposure -> frame read; measure it for your camera
camera_out_hz: 2.0             # frames on `camera` for watching (viz), JPEG, at most this often; 0: none
camera_out_width: 640          # px: wider frames are scaled down to this
camera_out_quality: 80         # JPEG quality 1..100
