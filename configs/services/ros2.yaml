# polyhop service ros2: the stack as ROS 2 topics over rmw_zenoh, goals from rviz (docs/ros2.md).
# Off unless `polyhop up --ros2` (or --set ros2.KEY=VALUE).
rate_hz: 20.0                 # odom and tf at this rate (each new state)
paths_hz: 5.0                 # plan and local_plan at most this often
obstacles_hz: 2.0             # changed obstacles at most this often
republish_s: 1.0              # unchanged obstacles again this often (an rviz that starts late)
domain_id: 0                  # ROS_DOMAIN_ID of the ROS 2 machines
namespace: ""                 # e.g. /archer: /archer/odom, ... (absolute topics stay as they are)
node_name: polyhop_bridge
frame_id: map                 # the planning frame (x, y on the floor, z up)
child_frame_id: base_link     # the torso
odom_topic: odom              # nav_msgs/msg/Odometry
tf_topic: /tf                 # tf2_msgs/msg/TFMessage (map -> base_link)
publish_tf: true
obstacles_topic: obstacles    # visualization_msgs/msg/MarkerArray
plan_topic: plan              # nav_msgs/msg/Path: the graph path
local_plan_topic: local_plan  # nav_msgs/msg/Path: the MPC reference
goal_topic: goal_pose         # geometry_msgs/msg/PoseStamped in: rviz's 2D Goal Pose
connect: ["tcp/127.0.0.1:7447"]   # the ROS side's zenoh router (ros2 run rmw_zenoh_cpp rmw_zenohd)
listen: []                    # peer mode only
mode: peer                    # peer (a router on this machine) | client (a router elsewhere)
type_hash: rihs01             # rihs01 (Iron and later) | none (Humble's rmw_zenoh)
depth: 10
line_width_m: 0.03
obstacle_z_m: 0.0
curve_samples: 8
goal_repeat_s: 0.5
goal_timeout_s: 5.0
timeout_s: 2.0
