# PPO+D on sparse Reacher (reward 1 - d/0.01 within 1 cm of the target, 150 steps) from 10 demos.
# Hyper-parameters: paper, Appendix A, Table 2 (64 envs, entropy 0.02); rho = 0.1, phi = 0.
/**:
  ros__parameters:
    task: sparse_reacher
    env_id: ppod_ros/SparseReacher-v0
    num_envs: 64
    seed: 0
    algo: ppod
    total_frames: 2000000
    run_dir: runs/sparse_reacher
    demo_dir: ppod_ros/data/demos/sparse_reacher
    ppo:
      num_steps: 2048
      num_minibatches: 32
      epochs: 10
      clip: 0.2
      gamma: 0.99
      gae_lambda: 0.95
      lr: 0.0002
      adam_eps: 0.00001
      entropy_coef: 0.02
      value_coef: 0.3
      max_grad_norm: 0.5
    model:
      kind: mlp
      hidden: [64, 64]
      frame_stack: 1
    replay:
      rho: 0.1
      phi: 0.0
      dv_capacity: 50
      dr_capacity: 51
      alpha: 10.0
      # A success is a real reach: return > 10, e.g. 10 steps held at the target's centre. With the
      # default 0, an untrained policy brushing the target (about 20 % of its episodes) counts, and
      # such flails fill D_R within 0.1 M frames and are replayed back (README, sparse Reacher).
      success_threshold: 10.0
