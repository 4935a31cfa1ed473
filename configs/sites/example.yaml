# A site config for `polyhop up --mode hardware --site FILE` (docs/hardware.md): where the robot
# hops. No scenario file in hardware mode: the obstacles come from the overhead camera, the
# start is the robot's measured state (the link), goals come from `polyhop goal X Y`.
# Loaded strictly (polyhop.deploy.site): an unknown key, a missing workspace or calibration, a
# bad value is an error naming this file and the key. Copy it and edit it for your arena.
name: example-arena
# [xmin, ymin, xmax, ymax], metres, in the world frame the calibration defines (its markers'
# floor frame): the robot plans only inside it, minus its tracking tube (configs/robots/archer.yaml
# tube.position_m) on each side, and the camera must see all of it (`polyhop up --check` says so)
workspace: [0.0, 0.0, 3.5, 2.5]
# optional first goal: [x, y] (at rest) or [x, y, vx, vy] (m, m/s); null: the robot hops in
# place where it stands until `polyhop goal X Y`
goal: null
# the overhead camera's calibration, from `polyhop calibrate` (docs/perception.md); relative to
# this file. Perception needs it to put the obstacles in the world frame.
calibration: calib.yaml
# the camera source, as a perception config's `camera:` section (device | video | folder);
# null: the perception config's (configs/perception/default.yaml: device 0)
camera: {type: device, index: 0}
