# The simulation of the paper, section V: m = 10, I = 5, R = 0.5, rho = 0.05, d = 1,
# k0 = 1000, k1 = 100, reference v_r = 2.5 m/s, w_r = 1 rad/s, cart from (0.1, 1, 0) at rest.
# I < m d^2: the paper's numbers are not a physical cart (see docs/), but they are what the
# paper ran, and its law tracks only for such numbers.
plant:
  ros__parameters:
    mass: 10.0
    inertia: 5.0
    wheel_radius: 0.05
    half_track: 0.5
    com_offset: 1.0
    initial_pose: [0.1, 1.0, 0.0]
    initial_velocity: [0.0, 0.0]
    control_period: 0.001
    substeps: 1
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
    law: paper
    k0: 1000.0
    k1: 100.0
    feedforward: false
    mass: 10.0
    inertia: 5.0
    wheel_radius: 0.05
    half_track: 0.5
    com_offset: 1.0
