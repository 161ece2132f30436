# PPO+D on sparse LunarLander (reward 1 only on landing at rest, 300-step limit) from 10 demos.
# Hyper-parameters: paper, Appendix A, Table 2 with the LunarLander changes (32 envs, entropy 0.01);
# rho = 0.3, phi = 0 as in the paper. The optimiser is Adam (the paper's table lists RMSprop's eps
# and alpha, but its text and the code base use Adam; eps 1e-5 is kept).
/**:
  ros__parameters:
    task: sparse_lunar_lander
    env_id: ppod_ros/SparseLunarLander-v0
    num_envs: 32
    seed: 0
    algo: ppod
    total_frames: 2000000
    run_dir: runs/sparse_lunar_lander
    demo_dir: ppod_ros/data/demos/sparse_lunar_lander
    ppo:
      num_steps: 2048
      num_minibatches: 32
      epochs: 10
      clip: 0.2
      gamma: 0.99
      gae_lambda: 0.95
      lr: 0.0002
      adam_eps: 0.00001
      entropy_coef: 0.01
      value_coef: 0.3
      max_grad_norm: 0.5
    model:
      kind: mlp
      hidden: [64, 64]
      frame_stack: 1
    replay:
      rho: 0.3
      phi: 0.0
      dv_capacity: 50
      dr_capacity: 51
      alpha: 10.0
