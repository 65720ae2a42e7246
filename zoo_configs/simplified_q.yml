# Simplified Q (CQL on SAC, no target network, NTK feature regulariser) for the RL Zoo:
#   python scripts/train.py --algo simplified_q --env VacuumGrasp-v0 -conf zoo_configs/simplified_q.yml --seed 0
#
# The env entries below are the PAPER's hyperparameters (appendix "Hyperparameters and Algorithmic Details"):
# 50 demos, 100K offline gradient steps at lr 3e-4, then 200 online attempts at lr 5e-5 (frozen image encoder),
# batch 512 (256 demo + 256 online, symmetric sampling), 60 gradient steps after every attempt, 3-step returns,
# CQL alpha 1.0 (distance-weighted, uniform proposal), NTK beta 0.2 (image) / 0.1 (robomimic low-dim),
# actor MLP 64 tanh, critic MLP 2048 ReLU. They need a GPU.
#
# The `cpu_scale` section at the end holds the CPU-SCALE variants (smaller nets, batches and phases) that finish
# on a 2-core machine; select them with `-params cpu_scale:True` (they override the paper entry of the env).
# A missing `demos:` file is recorded by the env's scripted demonstrator on first use (`n_demos` episodes).

VacuumGrasp-v0: &vacuum
  policy: MultiInputPolicy
  n_timesteps: 12000              # 200 attempts of 60 steps
  demos: demos/VacuumGrasp-v0_50.hdf5
  n_demos: 50
  offline_gradient_steps: 100000
  learning_rate: !!float 3e-4     # offline
  online_learning_rate: !!float 5e-5
  batch_size: 512
  buffer_size: 100000
  train_freq: [1, episode]
  gradient_steps: 60
  n_steps: 3
  gamma: 0.99
  cql_alpha: 1.0
  cql_mode: weighted              # the paper's penalty ("auto": the bounded margin form)
  actor_bc_coef: 0.0              # the paper has no BC term ("auto": 1.0 with demos)
  ent_coef: auto_1.0              # learned from 1.0 as the released code ("auto": fixed 0.01 with demos)
  ntk_coef: 0.2
  return_floor: false             # the paper's TD targets ("auto": raised to the Monte Carlo returns with demos)
  stats_window_size: 10           # rollout/success_rate and rollout/p_stop_rate over the last 10 episodes
  replay_buffer_class: DictDemoReplayBuffer
  replay_buffer_kwargs: "dict(demo_ratio=0.5, self_imitation=True, augment_offline=True)"
  policy_kwargs: "dict(net_arch=dict(pi=[64, 64], qf=[2048, 2048]), activation_fn=nn.Tanh, critic_activation_fn=nn.ReLU)"
  callback:
    - sb3_simplified_q.common.callbacks.CriticDiagnosticsCallback:
        freq: 1000

# The state mode (privileged item state instead of the wrist image): the same algorithm settings
VacuumGraspState-v0:
  <<: *vacuum
  demos: demos/VacuumGraspState-v0_50.hdf5

RobomimicLift-v0: &robomimic
  <<: *vacuum
  n_timesteps: 80000              # 200 attempts of at most 400 steps
  demos: demos/RobomimicLift-v0_50.hdf5
  online_learning_rate: !!float 3e-4   # no image encoder
  gradient_steps: -1              # one gradient step per env step of the attempt
  ntk_coef: 0.1

RobomimicCan-v0:
  <<: *robomimic
  demos: demos/RobomimicCan-v0_50.hdf5

RobomimicSquare-v0:
  <<: *robomimic
  demos: demos/RobomimicSquare-v0_50.hdf5

cpu_scale:
  # VacuumGrasp-v0 at CPU scale, end to end (the main job's image mode uses the shipped frozen encoder instead)
  VacuumGrasp-v0: &vacuum_cpu
    n_timesteps: 2400             # 40 attempts
    offline_gradient_steps: 1200
    online_learning_rate: !!float 3e-4   # the encoder is trained end to end here
    batch_size: 128
    gradient_steps: 20
    ent_coef: auto_0.01           # SAC's initial 1.0 decays too slowly in a short run (exploration P-stops the arm)
    policy_kwargs: "dict(net_arch=dict(pi=[64, 64], qf=[256, 256]), activation_fn=nn.Tanh, critic_activation_fn=nn.ReLU)"
  # the state mode: the main job's state settings (scripts/main_job.py --obs-mode state): the class's "auto" settings
  # with demos (the margin CQL form, the BC term 1.0 on the critic's slope, ent_coef 0.01, online lr 5e-5), which
  # are not the paper's (docs/robomimic.md, docs/results.md)
  VacuumGraspState-v0:
    <<: *vacuum_cpu
    n_timesteps: 12000            # 200 attempts at most
    offline_gradient_steps: 5000
    online_learning_rate: auto
    batch_size: 256
    gradient_steps: 60
    ent_coef: auto
    cql_mode: auto
    actor_bc_coef: auto
    return_floor: auto
  # robomimic at CPU scale: the same "auto" settings with demos as the grasp's state mode (docs/robomimic.md: 69% ->
  # 93% on Lift PH after 100 episodes), one update per env step of an episode of at most 400 steps
  RobomimicLift-v0: &robomimic_cpu
    <<: *vacuum_cpu
    n_timesteps: 40000            # 100 episodes at most
    offline_gradient_steps: 5000
    online_learning_rate: auto
    batch_size: 256
    gradient_steps: -1
    ent_coef: auto
    cql_mode: auto
    actor_bc_coef: auto
    return_floor: auto
    ntk_coef: auto
  # Can needs more precise actions than Lift: a 256x256 actor at lr 1e-4 (robomimic's BC rate) for 80K offline steps
  # (docs/robomimic.md, 3 seeds: best 89% (92 / 86 / 88), the mean over the seeds highest at 80K (83%), last (100K) 65%;
  # seed 0 at 3e-4: 50%; every learner's success falls after its peak, so keep the best checkpoint with
  # HeldOutEvalCallback(best_model_save_path=..., offline_eval_every=10000))
  RobomimicCan-v0:
    <<: *robomimic_cpu
    learning_rate: !!float 1e-4
    offline_gradient_steps: 80000
    policy_kwargs: "dict(net_arch=dict(pi=[256, 256], qf=[256, 256]), activation_fn=nn.Tanh, critic_activation_fn=nn.ReLU)"
  RobomimicSquare-v0:
    <<: *robomimic_cpu
