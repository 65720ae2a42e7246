# Behavioural cloning (the paper's BC baseline: Simplified Q's actor, MSE to the demo actions) for the RL Zoo:
#   python scripts/train.py --algo bc --env VacuumGrasp-v0 -conf zoo_configs/bc.yml --seed 0
# BC never steps the env: `n_timesteps` is its number of GRADIENT STEPS (`--eval-freq` counts gradient steps too).
#
# The env entries below are the PAPER's settings: 50 demos, the RL agents' actor (MLP 64 tanh), optimiser, learning
# rate 3e-4 and batch 512, 100K gradient steps; the image encoder is trained end to end with DrQ random shifts.
#
# The `cpu_scale` section at the end holds the CPU-SCALE variants that finish on a 2-core machine; select them with
# `-params cpu_scale:True`. A missing `demos:` file is recorded by the env's scripted demonstrator on first use.

VacuumGrasp-v0: &vacuum
  policy: MultiInputPolicy
  n_timesteps: 100000
  demos: demos/VacuumGrasp-v0_50.hdf5
  n_demos: 50
  learning_rate: !!float 3e-4
  batch_size: 512
  replay_buffer_class: DictDemoReplayBuffer
  replay_buffer_kwargs: "dict(augment_offline=True)"
  policy_kwargs: "dict(net_arch=[64, 64], activation_fn=nn.Tanh)"

# The state mode (privileged item state instead of the wrist image)
VacuumGraspState-v0:
  <<: *vacuum
  demos: demos/VacuumGraspState-v0_50.hdf5

RobomimicLift-v0:
  <<: *vacuum
  demos: demos/RobomimicLift-v0_50.hdf5

RobomimicCan-v0:
  <<: *vacuum
  demos: demos/RobomimicCan-v0_50.hdf5

RobomimicSquare-v0:
  <<: *vacuum
  demos: demos/RobomimicSquare-v0_50.hdf5

cpu_scale:
  VacuumGrasp-v0: &vacuum_cpu
    n_timesteps: 2000
    batch_size: 128
  VacuumGraspState-v0:
    <<: *vacuum_cpu
    batch_size: 256
  RobomimicLift-v0: &robomimic_cpu
    <<: *vacuum_cpu
    batch_size: 256
  RobomimicCan-v0:
    <<: *robomimic_cpu
  RobomimicSquare-v0:
    <<: *robomimic_cpu
