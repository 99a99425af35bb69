# Shared by the SAC and PPO recipes (sac_scvar.yaml, ppo_scvar.yaml).
defaults:
  - override hydra/hydra_logging: disabled
  - override hydra/job_logging: disabled

env: HopperVelocity        # HopperVelocity, AntVelocity, SafetyCarGoal1, SafetyCarButton1, SafetyCarCircle1, RiskToy, RiskToySmooth, RiskToySpread
seed: 0
device: cpu                # learner device
env_device: cpu
gamma: 0.99
cost_limit: null           # D; null: the env's
horizon: null              # T; null: the env's
threshold: null            # d; null: Eq. 19 from D, T and gamma
run_dir: null              # null: runs/<algorithm>-<env>-s<seed>-<time>
resume: null               # a run directory to continue
progress_bar: true
threads: null              # torch intra-op threads; null: torch's default (one per core). Use 1 when other work shares the cores (docs/benchmarks.md)

compile:                   # as TorchRL's sota-implementations; on CPU a compiled update is no faster than eager, a compiled Bellman-EM is (docs/benchmarks.md)
  compile: false           # torch.compile the update (loss, backward, optimizer step, target update)
  mode: null               # torch.compile's mode: default, reduce-overhead, max-autotune, max-autotune-no-cudagraphs; null: torch's default
  cudagraphs: false        # CUDA only: capture the (compiled) update in a tensordict CudaGraphModule
  bellman_em: null         # GMM critics: torch.compile only Bellman-EM, all but its draws (same targets up to float rounding); null: on where torch can compile it (on CPU a C++ compiler), else eager

network:
  hidden_size: 256
  hidden_layers: 2

loss:
  alpha: null              # risk level (tail probability); null: the preset's (0.5 for CVaR-type presets)
  num_components: 4        # K
  blend: 0.6               # beta
  num_samples: 500         # M
  regression: null         # parameters (the paper) or moments (docs/paper_errata.md §6); null: the preset's
  reseed_dead: null        # split the heaviest component into a dead one's place in the GMM targets (ours); null: the preset's (the paper: no)
  nonnegative_loc: null    # the GMM head's locations >= 0 (ours); null: the preset's (the paper: no)
  positive_map: null       # softplus or abs: how the GMM head keeps scales (and those locations) positive; abs never saturates (ours); null: the preset's (the paper: softplus)
  weight_floor: null       # SCVaR leaves out components lighter than this (docs/paper_errata.md §4); null: the preset's (the paper: 0)
  scvar_excess: null       # SCVaR plus sum_k w_k (CVaR_k - d)_+: same feasible set, a direction where every action violates (ours); null: the preset's (the paper: no)
  loc_range: null          # [low, high] the GMM head spreads its initial locations over; null: [0, the env's largest discounted cost return]
  augmented_scale: null    # WC-SAC's damp_scale / CAL's c; null: the preset's (10 for wcsac, cal, gmm_cal; 0 otherwise)
  nonnegative_coefficient: null  # clamp the actor's risk coefficient at 0; null: the preset's (CAL yes, WC-SAC no: official)

collector:
  kind: single             # single, multi_sync, multi_async, distributed, ray
  num_workers: 2           # processes for multi_*, distributed and ray
  num_envs: 1              # copies stepped as one batched env in each process (RiskToy and the velocity tasks)
  frames_per_batch: 1000
  total_frames: 1000000
  backend: gloo            # distributed: gloo or nccl
  launcher: mp             # distributed: mp (this machine) or submitit (SLURM)
  tcp_port: 10003
  ray_address: null        # ray: null = a local ray.init

eval:
  interval_frames: 10000
  episodes: 10             # per policy: the deterministic test policy and the stochastic training policy

checkpoint:
  interval_frames: 50000
  keep: 2

logger:
  backend: csv             # csv, tensorboard, wandb
  wandb_mode: offline      # offline (no network needed) or online
  project: torchrl-scvar

hydra:
  run:
    dir: .
  output_subdir: null
