# polyhop process graph: every service of the running stack, what it consumes and produces.
#
# `polyhop up` reads only this file to start the stack; `polyhop graph --check` validates it
# (every input has a producer active in the same mode, types match, timeouts agree with the
# service configs); `polyhop graph --mermaid` prints the diagram shown in docs/deploy.md.
#
# Per service:
#   command   argv run by the launcher (it appends --config, --scenario, --run-dir, --zenoh,
#             --ns, --mode and any --set overrides)
#   config    service config file, or one per mode ({sim: ..., hardware: ...})
#   modes     the modes the service runs in
#   scenario  whether it needs --scenario: true (in all its modes), false, or a list of modes
#   site      whether it needs --site (the site config: workspace, goal, camera calibration;
#             docs/hardware.md): the same forms; hardware mode has no scenario file
#   inputs    name -> {from: producer/output (or one per mode), type, delivery, timeout_s}
#             delivery "latest": the newest value is kept with its receive time; older than
#             timeout_s it is stale (.inf: never)
#   outputs   name -> {type, rate_hz}; the name is the key suffix polyhop/<robot>/<name>
#   restart   {policy: on-failure | never, max_restarts, backoff_s (doubles each time)}
#   critical  true: never restarted with reset state; when it dies or hangs the run stops and
#             fails (the sim: the robot's physical state cannot be restored). A service that is
#             not critical resumes from the live state when restarted (control reads the robot's
#             state from the link; the robot end holds its safe command meanwhile)
#   liveness  {heartbeat_timeout_s (2.0), startup_timeout_s (60)}: a running service whose
#             heartbeat is that late, or whose loop made no step for as long, is hung: the
#             launcher kills it (then restarts it, or stops the run if it is critical)
#   sched     the process's scheduling, every thread (polyhop/priority.py): {nice: -20..19} or
#             {rt_priority: 1..99} (SCHED_FIFO; needs root or CAP_SYS_NICE, else a warning and
#             normal priority). The event chain goes first, in its order obstacles -> planner
#             (30) -> mpc (20) -> control (10), then the sim (5: the robot end and, in sim
#             mode, the obstacle source), perception (3: the obstacle source in the other
#             modes; at normal priority a loaded machine gave it 7 % of a core and the obstacles
#             went stale), the bus recorder, the ROS 2 bridge and the visualiser (1: below them
#             all; at normal scheduling or nice 10 the FIFO services starved the visualiser
#             past its liveness limit and its recording was lost): with fewer cores than services
#             an obstacle change otherwise queues behind every busy process
#             (docs/benchmarks.md, "The running stack": on 2 cores, latency p99 143-194 ->
#             26-31 ms from the priorities alone; 16-19 ms with the rest of that section).
#             Control's own loop thread may go higher (control-hardware.yaml: 50).
#   optional  true: not started unless the run turns it on (record: `polyhop up --record-bus`)
#   wait_running_s  > 0: the services after it start once it runs (its heartbeat says so), or
#             after this many seconds (viz: its start-up gets the machine to itself)
#
# Every service also publishes its heartbeat on status/<name> (type Status, 4 Hz).
# The producer "user" is outside the stack (polyhop goal X Y).
version: 1
robot: archer
zenoh: local
# The 1 kHz UDP robot link (docs/robot-link.md), not a zenoh key: control <-> the robot end.
robot_link: {controller: control, robot: {sim: sim, hardware: robot, replay: sim}, rate_hz: 1000}

services:
  # first in the file: started first and stopped last, so it sees the others' first and last
  # messages. No inputs of its own: one raw subscription to polyhop/<robot>/** (every key)
  record:
    command: [polyhop, service, record]
    config: configs/services/record.yaml
    modes: [sim, hardware, replay]
    optional: true          # polyhop up --record-bus
    scenario: false
    outputs: {}             # <run-dir>/bus.mcap (docs/deploy.md, "Recording the bus")
    restart: {policy: on-failure, max_restarts: 2, backoff_s: 0.1}
    liveness: {heartbeat_timeout_s: 15.0}
    # the lowest FIFO priority: below every service of the stack, above normal processes. At
    # normal scheduling the others' start-up starved it on 2 cores: it was up 9 s after them
    # and missed the run's first seconds. It takes 4-6 % of a core (docs/deploy.md)
    sched: {rt_priority: 1}

  viz:
    command: [polyhop, service, viz]
    config: configs/services/viz.yaml
    modes: [sim, hardware, replay]
    scenario: false
    inputs:
      state: {from: control/state, type: State, delivery: latest, timeout_s: 2.0}
      obstacles: {from: {sim: sim/obstacles, hardware: perception/obstacles, replay: perception/obstacles}, type: Obstacles,
                  delivery: latest, timeout_s: 2.0}
      goal: {from: user/goal, type: Goal, delivery: latest, timeout_s: 2.0}
      graph_path: {from: planner/graph_path, type: GraphPath, delivery: latest, timeout_s: 2.0}
      reference: {from: mpc/reference, type: Reference, delivery: latest, timeout_s: 2.0}
      camera: {from: {sim: sim/camera, hardware: perception/camera, replay: perception/camera},
               type: Camera, delivery: latest, timeout_s: 2.0}   # the camera view
    outputs: {}
    restart: {policy: on-failure, max_restarts: 2, backoff_s: 0.1}
    liveness: {heartbeat_timeout_s: 15.0}    # below the FIFO services: a busy machine starves it
    # started before the stack, which starts once it runs: its start-up (rerun, the robot's
    # MJCF, the blueprint: 2-3 s of CPU) beside the FIFO services' loops got at most the 5 % of
    # a core the kernel keeps for normal processes, and short runs on 2 cores ended before it
    # ran (no final report, or a recording without the run). Stopped last, it flushes in peace
    wait_running_s: 30
    # the lowest FIFO priority, as the recorder and the bridge: at normal scheduling, once
    # running, the FIFO services' start-up and loops left its loop no step for 15 s (killed as
    # hung) in most stack runs on 2 cores. Its demand is bounded by its rates (10 Hz steps,
    # inputs decoded at most at their timeouts' rates)
    sched: {rt_priority: 1}

  sim:
    command: [polyhop, service, sim]
    config: {sim: configs/services/sim.yaml, replay: configs/services/sim-replay.yaml}
    modes: [sim, replay]      # replay: the robot end only; obstacles come from the video
    scenario: true
    inputs:
      graph_path: {from: planner/graph_path, type: GraphPath, delivery: latest,
                   timeout_s: .inf}    # the accepted goal; scripted "obstacle onto the path"
    outputs:
      obstacles: {type: Obstacles, rate_hz: 10, modes: [sim]}   # replay: perception's instead
      camera: {type: Camera, rate_hz: 0, modes: [sim]}    # reserved for perception in sim mode (off)
    restart: {policy: never}
    critical: true
    # below the chain: a restarted control's start-up (at FIFO 10) and the mpc starved it for
    # 2.6 s on 2 cores, and a critical service killed as hung ends the run
    liveness: {heartbeat_timeout_s: 5.0}
    sched: {rt_priority: 5}

  perception:
    command: [polyhop, service, perception]
    config: configs/services/perception.yaml
    modes: [hardware, replay]
    scenario: false
    site: [hardware]         # the calibration and the camera source
    inputs:
      state: {from: control/state, type: State, delivery: latest,
              timeout_s: 0.2}    # where the robot is: it is dropped from the obstacles (hardware)
      graph_path: {from: planner/graph_path, type: GraphPath, delivery: latest,
                   timeout_s: .inf}   # its goal_m: an obstacle on the goal is goal_blocked
    outputs:
      obstacles: {type: Obstacles, rate_hz: 4}
      camera: {type: Camera, rate_hz: 2}    # what it sees, JPEG, for watching (viz's camera view)
    restart: {policy: on-failure, max_restarts: 3, backoff_s: 0.1}
    liveness: {heartbeat_timeout_s: 5.0}
    sched: {rt_priority: 3}    # the obstacle source: above every normal process, below the robot end

  control:
    command: [polyhop, service, control]
    config: {sim: configs/services/control.yaml, hardware: configs/services/control-hardware.yaml,
             replay: configs/services/control.yaml}
    modes: [sim, hardware, replay]
    scenario: false
    inputs:
      reference: {from: mpc/reference, type: Reference, delivery: latest, timeout_s: 1.0}
      obstacles: {from: {sim: sim/obstacles, hardware: perception/obstacles, replay: perception/obstacles}, type: Obstacles,
                  delivery: latest, timeout_s: 2.0}    # the collision monitor's own source
    outputs:
      state: {type: State, rate_hz: 200}
    restart: {policy: on-failure, max_restarts: 3, backoff_s: 0.1}
    # A healthy controller killed by mistake is worse than a hung one found late: the robot's
    # own watchdog applies its safe command 20 ms after commands stop, the launcher only
    # restarts. On 2 cores the planner's and the MPC's start-up (FIFO 30 / 20) starved it for
    # 2.1 s once, and a 2 s limit killed it.
    liveness: {heartbeat_timeout_s: 5.0}
    sched: {rt_priority: 10}

  planner:
    command: [polyhop, service, planner]
    config: configs/services/planner.yaml
    modes: [sim, hardware, replay]
    scenario: [sim, replay]
    site: [hardware]         # the workspace and the initial goal
    inputs:
      obstacles: {from: {sim: sim/obstacles, hardware: perception/obstacles, replay: perception/obstacles}, type: Obstacles,
                  delivery: latest, timeout_s: 2.0}
      state: {from: control/state, type: State, delivery: latest, timeout_s: 0.5}
      goal: {from: user/goal, type: Goal, delivery: latest, timeout_s: .inf}
      reference: {from: mpc/reference, type: Reference, delivery: latest,
                  timeout_s: 0.5}    # what control tracks: new plans start on it (stitching)
    outputs:
      graph_path: {type: GraphPath, rate_hz: 10}
    restart: {policy: on-failure, max_restarts: 3, backoff_s: 0.1}
    sched: {rt_priority: 30}

  mpc:
    command: [polyhop, service, mpc]
    config: configs/services/mpc.yaml
    modes: [sim, hardware, replay]
    scenario: [sim, replay]
    site: [hardware]         # the workspace
    inputs:
      graph_path: {from: planner/graph_path, type: GraphPath, delivery: latest, timeout_s: .inf}
      state: {from: control/state, type: State, delivery: latest, timeout_s: 0.5}
      obstacles: {from: {sim: sim/obstacles, hardware: perception/obstacles, replay: perception/obstacles}, type: Obstacles,
                  delivery: latest, timeout_s: 2.0}
    outputs:
      reference: {type: Reference, rate_hz: 100}
    restart: {policy: on-failure, max_restarts: 3, backoff_s: 0.1}
    sched: {rt_priority: 20}

  # ROS 2 topics over rmw_zenoh (docs/ros2.md): odometry, tf, obstacles as markers, the graph
  # path and the reference as paths, to a ROS 2 machine's zenoh router; rviz goals back in
  ros2:
    command: [polyhop, service, ros2]
    config: configs/services/ros2.yaml
    modes: [sim, hardware, replay]
    optional: true          # polyhop up --ros2 (or any --set ros2.KEY=VALUE)
    scenario: false
    inputs:
      state: {from: control/state, type: State, delivery: latest, timeout_s: 2.0}
      obstacles: {from: {sim: sim/obstacles, hardware: perception/obstacles, replay: perception/obstacles}, type: Obstacles,
                  delivery: latest, timeout_s: 2.0}
      graph_path: {from: planner/graph_path, type: GraphPath, delivery: latest, timeout_s: 2.0}
      reference: {from: mpc/reference, type: Reference, delivery: latest, timeout_s: 2.0}
    outputs:
      goal: {type: Goal, rate_hz: 0}    # a goal from rviz (goal_pose), repeated until answered
    restart: {policy: on-failure, max_restarts: 2, backoff_s: 0.1}
    liveness: {heartbeat_timeout_s: 15.0}
    # the lowest FIFO priority, as the recorder's: at normal scheduling a loaded 2-core machine
    # starved it (and viz) through a whole 40 s run, its start-up done only as the run ended.
    # What it takes is bounded by its rates (paths_hz, obstacles_hz; docs/ros2.md, Cost)
    sched: {rt_priority: 1}
