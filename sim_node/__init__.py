"""``sim_node``: hosts env slots and steps them in lockstep with the learner (or in real time on
``cmd_vel`` for tele-operation). A thin ROS 2 adapter around :class:`ppod_ros.algo.sources.LiveSlot`;
see docs/ros.md for its topics, services and parameters."""
