# PPO+D on the reduced two_boxes_hard arena (two_boxes_hard_mini: half-size arena, 64x64 RGB, shorter limit), sized
# for a 2-core machine. Same algorithm settings as the full task (Table 1) except: 8 envs, rollouts
# of 256 steps, 4 minibatches and a learning rate of 2.5e-4 (the paper's 1e-5 is tuned for 14 envs
# x 1000 steps and tens of millions of frames).
/**:
  ros__parameters:
    task: two_boxes_hard_mini
    env_id: ppod_ros/TwoBoxesHardMini-v0
    num_envs: 8
    seed: 0
    algo: ppod
    total_frames: 2000000
    run_dir: runs/two_boxes_hard_mini
    demo_dir: ppod_ros/data/demos/two_boxes_hard_mini
    ppo:
      num_steps: 256
      num_minibatches: 4
      epochs: 4
      clip: 0.15
      gamma: 0.998
      gae_lambda: 0.95
      lr: 0.00025
      adam_eps: 0.00001
      entropy_coef: 0.02
      value_coef: 0.1
      max_grad_norm: 0.5
    model:
      kind: cnn_gru
      gru_hidden: 256
      frame_stack: 4
    replay:
      rho: 0.1
      phi: 0.3
      dv_capacity: 50
      dr_capacity: 51
      alpha: 10.0
    bc:
      epochs: 3000  # the paper's 3,000 BC updates: the recurrent model takes one demonstration a batch
