"""
Nonlinear decoupling control of a differential-drive cart, as ROS 2 nodes.

The package is in layers, each importing only those above it in this list:

- ``core``: the cart's model, the paper's forms, the laws, references, input guards and
  the closed loop; numpy and floats only;
- ``bags``: CDR and rosbag2 MCAP bags, written and read; no rclpy;
- ``nodes``: the plant, reference and controller nodes and what they share (parameters,
  diagnostics, QoS, messages, process lifetime, composition);
- ``tools``: the executables around the nodes (recorder, replay, sim, plot, compare);
- ``bench``: the benchmarks;
- ``executables``: the entry points, which handle the stop signals before they import the
  module of the executable they run.
"""

# Executable name -> module whose main() it runs; setup.py installs one entry per row.
EXECUTABLES = {
    'plant_node': 'tiny_decoupling.nodes.plant',
    'reference_node': 'tiny_decoupling.nodes.reference',
    'controller_node': 'tiny_decoupling.nodes.controller',
    'odometry_node': 'tiny_decoupling.nodes.odometry',
    'recorder': 'tiny_decoupling.tools.recorder',
    'sim': 'tiny_decoupling.tools.sim',
    'plot': 'tiny_decoupling.tools.plot',
    'compare': 'tiny_decoupling.tools.compare',
    'identify': 'tiny_decoupling.tools.identify',
    'replay': 'tiny_decoupling.tools.replay',
    'recorder_bench': 'tiny_decoupling.bench.recorder',
    'bench': 'tiny_decoupling.bench.lockstep',
}
