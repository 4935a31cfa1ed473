# polyhop service perception: overhead camera -> obstacles (docs/perception.md).
rate_hz: 30.0                  # loop rate: at most this many frames per second
perception_config: configs/perception/default.yaml   # camera, segmenter, calibration
perception_overrides: []       # edits of that file, e.g. ["calibration=calib.yaml", "camera.index=1"]
exit_at_end: true              # a video or folder source that ends stops the service
log_obstacles: true            # with --run-dir: obstacles_perception.jsonl
