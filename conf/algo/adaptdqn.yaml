# AdaptDQN: one Q-network on the state augmented with theta (52 inputs; 64-32-16 LeakyReLU(0.1); 5 outputs),
# trained on types drawn from Theta_0.25; at test time the greedy action for (s_t, theta_t).
#   python train.py algo=adaptdqn                          # the paper's training (regression on Q*)
#   python train.py algo=adaptdqn algo.train.target=td     # standard DQN on the env's rewards
#   python train.py algo=adaptdqn algo.train.checkpoint=/path/checkpoint.pt   # evaluate a trained network
name: adaptdqn
train:
  _target_: rp_torchrl.algos.adaptdqn
  target: qstar             # qstar (the paper: regress the 5 outputs on Q*_theta_iter) | td (DQNLoss, replay, target)
  checkpoint: null          # a checkpoint.pt of another run: evaluated as is, or trained on with algo.train.resume=true
  resume: false             # (a killed run continues in its own folder with the top-level resume=true)
  checkpoint_every: null    # batches between checkpoints of the run folder's checkpoint.pt (null: every
                            # episode, 20 batches; a multiple of that), also written at SIGTERM / Ctrl-C
  total_frames: 12000000    # env steps of the budget (468 batches; about 2 minutes of training here, docs/policies.md)
  num_envs: 1024            # instances of the batched GatheringEnv, each with its own theta_iter
  steps_per_batch: 25
  updates_per_batch: 256    # Adam steps after each collected batch (119,808 in all)
  minibatch_size: 1024
  lr: 0.01                  # cosine from lr to lr_final over training
  lr_final: 1.0e-05
  exploration_init: 1.0     # epsilon-greedy, linear from exploration_init to exploration_end over training
  exploration_end: 0.01
  train_grid_step: 0.25     # Theta_train
  target_scale: null        # null: 1 - gamma (the network predicts (1 - gamma) Q)
  replay_size: 1000000      # td only
  target_update_tau: 0.005  # td only
  num_threads: 1            # torch threads while training on CPU
