# PPO+D on the two_boxes_easy arena (84x84 RGB, frame stack 4, 9 actions) from its one tele-operated demo.
# Hyper-parameters: paper, Appendix A, Table 1 (rho 0.1, phi 0.3, |D_V|_0 50, |D_R|_0 51, alpha 10).
# The paper trained ~1.3 M frames/h on 32 CPUs and 3 GPUs; on a 2-core machine use the _mini variant.
/**:
  ros__parameters:
    task: two_boxes_easy
    env_id: ppod_ros/TwoBoxesEasy-v0
    num_envs: 14
    env_processes: 2  # ppod train: the envs step in 2 worker processes (docs/arenas.md, "Training throughput")
    seed: 0
    algo: ppod
    total_frames: 20000000
    run_dir: runs/two_boxes_easy
    demo_dir: ppod_ros/data/demos/two_boxes_easy
    ppo:
      num_steps: 1000
      num_minibatches: 6
      epochs: 4
      clip: 0.15
      gamma: 0.998
      gae_lambda: 0.95
      lr: 0.00001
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
