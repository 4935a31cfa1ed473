# polyhop perception: overhead camera -> convex obstacle polygons (docs/perception.md).
camera:                        # frame source: device | video | folder | topic | fake
  type: device
  index: 0                     # cv2.VideoCapture index (or `path:` for a URL / device file)
segmenter:                     # opencv (default) | promptable | sam2
  type: opencv
geometry:
  min_area_px: 30              # drop masks smaller than this
  min_area_m2: 0.002           # drop polygons smaller than this (m²)
  max_vertices: 16             # at most this many vertices per obstacle
  simplify_tol_m: 0.004        # conservative simplification tolerance (m)
  obstacle_min_height_m: 0.0   # lower bound of obstacle heights; 0 = whole silhouette (safe)
calibration: null              # calib.yaml from `polyhop calibrate` (required by the service)
rate_hz: 10.0                  # at most this many frames per second
ignore_markers: true           # mask the calibration markers out of every frame
marker_margin: 0.35            # ... enlarged by this fraction of their side on each side
roi_m: null                    # [xmin, ymin, xmax, ymax]: keep obstacles whose centroid is inside
prompts_px: []                 # click prompts [[u, v], ...] applied on the first frame
robot_mask:                    # the robot's two parts, body frame (perception/robot_mask.py): an
  body_radius_m: 0.125         # instance with at most max_outside_px pixels outside their
  body_below_m: 0.05           # silhouette is the robot and is dropped (the service does it in
  body_above_m: 0.10           # hardware mode, from control's state)
  leg_length_m: 0.38           # torso centre to the foot's bottom
  leg_radius_m: 0.02
  pad_m: 0.03                  # motion between frame and state, calibration error (m)
  lean_m: 0.0                  # without a camera centre in the calibration: growth for the lean
  max_outside_px: 12
