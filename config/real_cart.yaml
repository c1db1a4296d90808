# A cart of a real size under ros2_control, simulated with what its hardware brings:
# m = 30 kg, wheels of 0.1 m radius 0.5 m apart, point c d = 0.2 m ahead of the axle and
# I = 2.2 kg m^2 about it (> m d^2 = 1.2: physical). Its wheel encoders count 4096 ticks a
# revolution and its joint states come at 100 Hz, 4 ms late, with noisy velocities; its
# motors follow a command with a 10 ms lag against Coulomb friction. The controller reads
# odometry of base_link at the axle centre, dead-reckoned from the encoders by odometry_node,
# as it would read diff_drive_controller's; the plant's exact odometry is ground_truth.
plant:
  ros__parameters:
    mass: 30.0
    inertia: 2.2
    wheel_radius: 0.1
    half_track: 0.25
    com_offset: 0.2
    initial_pose: [0.1, -0.1, 0.0]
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
    shape: circle
    linear_velocity: 0.8
    angular_velocity: 0.4
    initial_pose: [0.0, 0.0, 0.0]
    com_offset: 0.2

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
