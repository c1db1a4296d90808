# The cart of real_cart.yaml, with its encoders, noise, late sensors and lagging motors,
# tracking a planner's path as Nav2 would send one: 2 m straight, a quarter circle of 1 m
# radius and 2 m straight, as poses 5 cm apart (given here as path_waypoints, so that sim
# runs it with no planner). The reference cart drives along it within its limits and stops
# at its end; point c of the plant starts where the reference's does, com_offset along the
# path from its first point.
plant:
  ros__parameters:
    mass: 30.0
    inertia: 2.2
    wheel_radius: 0.1
    half_track: 0.25
    com_offset: 0.2
    initial_pose: [0.2, 0.0, 0.0]
    initial_velocity: [0.0, 0.0]
    control_period: 0.001
    publish_rate: 100.0
    linear_friction: 3.0
    angular_friction: 0.3
    encoder_resolution: 4096
    joint_velocity_noise: 0.05
    sensor_delay: 0.004
    actuator_time_constant: 0.01
    coulomb_friction: 0.15
    seed: 1
    mode: lockstep

odometry:
  ros__parameters:
    wheel_radius: 0.1
    half_track: 0.25
    com_offset: 0.2
    odom_point: axle

reference:
  ros__parameters:
    shape: path
    max_linear_velocity: 0.8
    max_angular_velocity: 0.8
    max_linear_acceleration: 0.5
    max_angular_acceleration: 1.0
    com_offset: 0.2
    path_waypoints: [
      0.0, 0.0, 0.05, 0.0, 0.1, 0.0, 0.15, 0.0, 0.2, 0.0, 0.25, 0.0,
      0.3, 0.0, 0.35, 0.0, 0.4, 0.0, 0.45, 0.0, 0.5, 0.0, 0.55, 0.0,
      0.6, 0.0, 0.65, 0.0, 0.7, 0.0, 0.75, 0.0, 0.8, 0.0, 0.85, 0.0,
      0.9, 0.0, 0.95, 0.0, 1.0, 0.0, 1.05, 0.0, 1.1, 0.0, 1.15, 0.0,
      1.2, 0.0, 1.25, 0.0, 1.3, 0.0, 1.35, 0.0, 1.4, 0.0, 1.45, 0.0,
      1.5, 0.0, 1.55, 0.0, 1.6, 0.0, 1.65, 0.0, 1.7, 0.0, 1.75, 0.0,
      1.8, 0.0, 1.85, 0.0, 1.9, 0.0, 1.95, 0.0, 2.0, 0.0, 2.0506, 0.0013,
      2.1012, 0.0051, 2.1514, 0.0115, 2.2013, 0.0205, 2.2507, 0.0319, 2.2994, 0.0459, 2.3473, 0.0622,
      2.3944, 0.081, 2.4404, 0.1022, 2.4853, 0.1257, 2.529, 0.1514, 2.5713, 0.1792, 2.6121, 0.2092,
      2.6514, 0.2412, 2.689, 0.2752, 2.7248, 0.311, 2.7588, 0.3486, 2.7908, 0.3879, 2.8208, 0.4287,
      2.8486, 0.471, 2.8743, 0.5147, 2.8978, 0.5596, 2.919, 0.6056, 2.9378, 0.6527, 2.9541, 0.7006,
      2.9681, 0.7493, 2.9795, 0.7987, 2.9885, 0.8486, 2.9949, 0.8988, 2.9987, 0.9494, 3.0, 1.0,
      3.0, 1.05, 3.0, 1.1, 3.0, 1.15, 3.0, 1.2, 3.0, 1.25, 3.0, 1.3,
      3.0, 1.35, 3.0, 1.4, 3.0, 1.45, 3.0, 1.5, 3.0, 1.55, 3.0, 1.6,
      3.0, 1.65, 3.0, 1.7, 3.0, 1.75, 3.0, 1.8, 3.0, 1.85, 3.0, 1.9,
      3.0, 1.95, 3.0, 2.0, 3.0, 2.05, 3.0, 2.1, 3.0, 2.15, 3.0, 2.2,
      3.0, 2.25, 3.0, 2.3, 3.0, 2.35, 3.0, 2.4, 3.0, 2.45, 3.0, 2.5,
      3.0, 2.55, 3.0, 2.6, 3.0, 2.65, 3.0, 2.7, 3.0, 2.75, 3.0, 2.8,
      3.0, 2.85, 3.0, 2.9, 3.0, 2.95, 3.0, 3.0]

controller:
  ros__parameters:
    law: io_linearization
    k0: 100.0
    k1: 20.0
    feedforward: true
    odom_point: axle
    linear_friction: 3.0
    angular_friction: 0.3
    coulomb_friction: 0.15
    mass: 30.0
    inertia: 2.2
    wheel_radius: 0.1
    half_track: 0.25
    com_offset: 0.2
