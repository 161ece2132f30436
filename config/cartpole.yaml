# Vanilla PPO on CartPole-v1: the quick learning-mechanics check used by the tests.
/**:
  ros__parameters:
    task: cartpole
    env_id: CartPole-v1
    num_envs: 4
    seed: 0
    algo: ppo
    total_frames: 60000
    run_dir: runs/cartpole
    ppo:
      num_steps: 256
      num_minibatches: 4
      epochs: 10
      clip: 0.2
      gamma: 0.99
      gae_lambda: 0.95
      lr: 0.001
      entropy_coef: 0.0
      value_coef: 0.5
    model:
      kind: mlp
      hidden: [64, 64]
