# Two carts of the paper tracking one reference, in one deterministic lockstep run:
#   /reference: the paper's circle, waiting for both controllers before it answers /clock.
#   /cart0: plant (owns /clock, waits each step for /cart1's odom) and controller.
#   /cart1: plant (follows /clock) and controller.
# Every cart node is started with -r __ns:=/cartN -r reference:=/reference; see README.md.
# bench runs fleets of any size from the same layout (tiny_decoupling/composition.py).
/**/plant:
  ros__parameters:
    mass: 10.0
    inertia: 5.0
    wheel_radius: 0.05
    half_track: 0.5
    com_offset: 1.0
    initial_pose: [0.1, 1.0, 0.0]
    control_period: 0.001
/cart0/plant:
  ros__parameters:
    follower_topics: [/cart1/odom]
/cart1/plant:
  ros__parameters:
    publish_clock: false
/reference:
  ros__parameters:
    shape: circle
    linear_velocity: 2.5
    angular_velocity: 1.0
    com_offset: 1.0
    reference_subscribers: 2
/**/controller:
  ros__parameters:
    law: paper
    k0: 1000.0
    k1: 100.0
    mass: 10.0
    inertia: 5.0
    wheel_radius: 0.05
    half_track: 0.5
    com_offset: 1.0
