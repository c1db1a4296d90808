# Identification: the cart of real_cart.yaml (encoders, noise, late sensors, lagging motors,
# friction) driven by the excitation reference while its controller has only a rough model
# of it: mass and inertia 30 % high, no friction. The feedback keeps the cart on the
# reference; the bag's joint states and efforts are what `identify` fits (docs/identify.md):
#   sim --params-file config/excitation.yaml --duration 30 --out runs/excitation
#   identify runs/excitation/bag --wheel-radius 0.1 --half-track 0.25 --com-offset 0.2 \
#       --out runs/identified.yaml
plant:
  ros__parameters:
    mass: 30.0
    inertia: 2.2
    wheel_radius: 0.1
    half_track: 0.25
    com_offset: 0.2
    initial_pose: [0.0, 0.0, 0.0]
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
    shape: excitation
    excitation_radius: 2.0
    com_offset: 0.2

controller:
  ros__parameters:
    law: io_linearization
    k0: 100.0
    k1: 20.0
    feedforward: true
    odom_point: axle
    linear_friction: 0.0
    angular_friction: 0.0
    coulomb_friction: 0.0
    mass: 39.0
    inertia: 2.86
    wheel_radius: 0.1
    half_track: 0.25
    com_offset: 0.2
