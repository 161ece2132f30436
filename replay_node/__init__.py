"""``replay_node``: D_R, D_V and the episode schedule; records live episodes and serves replayed
ones on the simulator's own topics. A thin ROS 2 adapter around
:class:`ppod_ros.algo.sources.Coordinator`; see docs/ros.md."""
