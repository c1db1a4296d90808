# A physically consistent cart of about the paper's size: m = 10 kg, d = 1 m and
# I = 15 kg m^2 > m d^2, so its mass matrix is positive definite. The paper's law diverges
# for such a cart (docs/model.md); io_linearization tracks it exactly.
plant:
  ros__parameters:
    mass: 10.0
    inertia: 15.0
    wheel_radius: 0.05
    half_track: 0.5
    com_offset: 1.0
    initial_pose: [0.1, 1.0, 0.0]
    initial_velocity: [0.0, 0.0]
    control_period: 0.001
    mode: lockstep

reference:
  ros__parameters:
    shape: circle
    linear_velocity: 2.5
    angular_velocity: 1.0
    initial_pose: [0.0, 0.0, 0.0]
    com_offset: 1.0

controller:
  ros__parameters:
    law: io_linearization
    k0: 1000.0
    k1: 100.0
    feedforward: true
    mass: 10.0
    inertia: 15.0
    wheel_radius: 0.05
    half_track: 0.5
    com_offset: 1.0
