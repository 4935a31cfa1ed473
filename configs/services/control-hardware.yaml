# polyhop service control on the robot computer, talking to the real robot (mode hardware).
# Same fields as control.yaml; only the link differs: the robot's firmware address.
rate_hz: 1000.0
state_hz: 200.0
link:
  type: udp
  robot_host: 192.168.10.50   # the robot's embedded board (edit for your robot)
  robot_port: 47001
  bind_host: 192.168.10.1     # this machine's address on the robot's network (edit): states
                              # arrive there, and only from robot_host:robot_port
  bind_port: 47002
  watchdog_s: 0.02            # the real link: tighter than in sim
  key_file: null              # REQUIRED: the link key the robot's firmware holds
                              # (`polyhop link keygen FILE`, docs/robot-link.md)
reference_timeout_s: 1.0
record: true                  # with a run dir: every tick (state, reference, command) to control.npz
# real-time preparation of this process (docs/benchmarks.md, "Control"); each falls back with a
# warning where the OS refuses (SCHED_FIFO needs CAP_SYS_NICE or root)
rt_priority: 50               # SCHED_FIFO priority (null: normal scheduling)
cpu: null                     # pin to this CPU (null: any); best an isolated core (isolcpus)
lock_memory: true             # mlockall: no page fault waits on the disk
