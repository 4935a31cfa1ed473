# polyhop service viz: everything on the bus, logged to rerun (recording.rrd in the run dir).
rate_hz: 10.0
live: none                    # none | connect (to a running `rerun` viewer) | serve (gRPC)
url: rerun+http://127.0.0.1:9876/proxy
trail_s: 10.0
curve_samples: 8
timeout_s: 2.0
