# One cart chases another, all through topics, in one deterministic lockstep run:
#   /cart2: plant (owns /clock), reference (the paper's circle), controller: the paper's run.
#   /cart1: plant (follows /clock) started elsewhere, controller whose reference is
#           /cart2/odom (remap reference:=/cart2/odom).
# Start each node with --ros-args -r __ns:=/cartN --params-file config/chase.yaml; see
# README.md for the command lines.
/cart2/plant:
  ros__parameters:
    initial_pose: [0.1, 1.0, 0.0]
    follower_topics: [/cart1/odom]
    odom_subscribers: 2  # its own controller and the chaser's
/cart2/reference:
  ros__parameters:
    shape: circle
    linear_velocity: 2.5
    angular_velocity: 1.0
/cart2/controller:
  ros__parameters:
    law: paper
/cart1/plant:
  ros__parameters:
    initial_pose: [-1.0, -1.0, 1.0]
    publish_clock: false
/cart1/controller:
  ros__parameters:
    law: paper
