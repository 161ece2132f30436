# The small sparse hard-exploration task that ships with the tests (ppod_ros/envs/toy.py): a
# 12-cell combination lock, one demonstration. PPO+D learns it in about 1e5 frames; vanilla PPO
# (a random policy succeeds with probability ~1.5e-6 per episode) does not.
/**:
  ros__parameters:
    task: corridor
    env_id: ppod_ros/Corridor-v0
    num_envs: 8
    seed: 0
    algo: ppod
    total_frames: 100000
    run_dir: runs/test_corridor
    demo_dir: ppod_ros/data/demos/corridor
    ppo:
      num_steps: 128
      num_minibatches: 4
      epochs: 4
      clip: 0.2
      gamma: 0.99
      gae_lambda: 0.95
      lr: 0.001
      entropy_coef: 0.01
      value_coef: 0.5
    model:
      kind: mlp
      hidden: [64, 64]
    replay:
      rho: 0.1
      phi: 0.0
    log:
      checkpoint_every: 10  # a restarted learner resumes from here (cheap: a 64x64 MLP)
