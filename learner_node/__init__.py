"""``learner_node``: the policy, rollout storage and PPO(+D) update behind the step topics.
A thin ROS 2 adapter around :class:`ppod_ros.algo.learner.Learner`; see docs/ros.md."""
