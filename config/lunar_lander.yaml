# Vanilla PPO on dense LunarLander-v3 with Stable-Baselines3's PPO defaults (8 envs, n_steps 2048,
# batch 64, 10 epochs, tanh 64x64): the configuration bench/ppo_vs_sb3.py compares against SB3.
/**:
  ros__parameters:
    task: lunar_lander
    env_id: LunarLander-v3
    num_envs: 8
    seed: 0
    algo: ppo
    total_frames: 1000000
    run_dir: runs/lunar_lander
    ppo:
      num_steps: 2048
      num_minibatches: 256   # 8 * 2048 / 64
      epochs: 10
      clip: 0.2
      gamma: 0.99
      gae_lambda: 0.95
      lr: 0.0003
      adam_eps: 0.00001
      entropy_coef: 0.0
      value_coef: 0.5
      max_grad_norm: 0.5
    model:
      kind: mlp
      hidden: [64, 64]
