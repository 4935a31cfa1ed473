# polyhop service control: the 1 kHz hopper controller over the robot link.
rate_hz: 1000.0
state_hz: 200.0               # rate of the published state (planner, mpc, viz)
link:                         # polyhop.control.link.UdpLinkConfig (docs/robot-link.md)
  type: udp
  robot_host: 127.0.0.1       # the robot / sim receives commands here ...
  robot_port: 47001
  bind_host: 127.0.0.1        # ... and this process receives its states here
  bind_port: 47002
  watchdog_s: 0.05            # no valid state for this long: safe command, link_ok false
  key_file: null              # the link key (polyhop up makes one per run: <run-dir>/link.key)
reference_timeout_s: 1.0
record: true                  # with a run dir: every tick (state, reference, command) to control.npz
