"""The algorithm: actor-critics, rollout storage, PPO / PPO+BC / GAIL / BC, the learner, the replay
store D_R / D_V with the schedule of Eq. 5, step sources and checkpoints."""
