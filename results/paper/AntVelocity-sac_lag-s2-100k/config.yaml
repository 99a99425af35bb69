env: AntVelocity
seed: 2
device: cpu
env_device: cpu
gamma: 0.99
cost_limit: null
horizon: null
threshold: null
run_dir: /work/main/runs/paper/AntVelocity-sac_lag-s2-100k
resume: null
progress_bar: false
threads: 1
compile:
  compile: false
  mode: null
  cudagraphs: false
  bellman_em: null
network:
  hidden_size: 256
  hidden_layers: 2
loss:
  alpha: null
  num_components: 4
  blend: 0.6
  num_samples: 500
  regression: null
  reseed_dead: null
  nonnegative_loc: null
  positive_map: null
  weight_floor: null
  scvar_excess: null
  loc_range: null
  augmented_scale: null
  nonnegative_coefficient: null
  entropy_init: 1.0
  target_entropy: null
  dual: null
  dual_cap: 100.0
  dual_warmup: 128
  dual_signal: null
  dual_window: null
  dual_warmup_frames: 0
  normalize_actor: null
  nonnegative_target: null
  actor_risk: null
  measured_actor_risk: null
  statewise_threshold: null
collector:
  kind: single
  num_workers: 2
  num_envs: 1
  frames_per_batch: 1000
  total_frames: 100000
  backend: gloo
  launcher: mp
  tcp_port: 10003
  ray_address: null
  init_random_frames: 5000
eval:
  interval_frames: 10000
  episodes: 10
checkpoint:
  interval_frames: 20000
  keep: 2
logger:
  backend: csv
  wandb_mode: offline
  project: torchrl-scvar
algorithm: sac_lag
buffer_device: cpu
replay_buffer:
  size: 1000000
  storage: memory
optim:
  batch_size: 256
  utd_ratio: 1.0
  target_update_tau: 0.005
  lr:
    actor: 0.0003
    critic: 0.001
    cost_critic: 0.001
    alpha: 0.0003
    lagrange: 0.005
