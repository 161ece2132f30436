"""ppod_ros: PPO+D (Libardi et al., ICML 2021) as a ROS 2 training stack.

The core package is transport-agnostic: everything here runs without DDS. The node packages
(``sim_node``, ``replay_node``, ``learner_node``) only translate ROS messages to and from the
types in :mod:`ppod_ros.core.protocol`.
"""

__version__ = "0.1.0"
