# polyhop service viz: the run as a rerun recording (recording.rrd in the run dir, with its
# layout), and optionally a live viewer (docs/deploy.md, "Watching a run").
rate_hz: 10.0
live: none                    # none | connect (to a running `rerun`) | serve (a relay) | web (relay + web viewer)
url: rerun+http://127.0.0.1:9876/proxy   # live: connect: the viewer or relay to stream to
bind: 127.0.0.1               # serve, web: listen address (loopback; 0.0.0.0: every interface)
grpc_port: 9876               # serve, web: the relay's port (0: a free one)
web_port: 9090                # web: the web viewer's HTTP port (0: a free one)
advertise_host: null          # host in the printed URLs (null: the bind address, or this machine's name for 0.0.0.0)
server_memory_limit: 1GiB     # serve, web: history buffered for viewers that connect late
trail_s: 10.0
curve_samples: 8
timeout_s: 2.0
redraw_tol_m: 0.001           # obstacles that moved less than this are not logged again
obstacle_height_m: 0.1        # drawing height of the obstacle prisms (0: flat footprints)
camera_view: auto             # the camera view: auto (replay and hardware modes) | on | off
camera_hz: 2.0                # camera frames logged at most this often (0: none)
calibration: null             # camera calibration for the overlay (null: the site's or perception's)
