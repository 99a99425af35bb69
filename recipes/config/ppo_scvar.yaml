# GMM-SPPO and the PPO baselines (ppo, ppo_lag, cvar_ppo). Defaults of TorchRL's PPO sota recipe for MuJoCo.
#   python recipes/ppo_scvar.py algorithm=ppo_lag env=SafetyCarGoal1 seed=1
defaults:
  - base
  - _self_

algorithm: gmm_sppo

loss:
  clip_epsilon: 0.2
  gae_lambda: 0.95
  entropy_coeff: 0.0
  critic_coeff: 0.5
  dual_signal: states      # states (Risk(s) <= d at every state), initial (start states) or episode_cost (OmniSafe's PPO-Lag)
  dual: null               # null: the preset's (batch: one kappa from dual_signal); statewise: kappa(s) per state (needs dual_signal=states)
  dual_cap: 100.0          # statewise: the largest kappa(s)
  dual_warmup: 128         # statewise: updates without a dual step

collector:
  frames_per_batch: 2048
  total_frames: 1001472    # 489 batches: the first multiple of frames_per_batch from 1M

optim:
  num_epochs: 10
  minibatch_size: 64
  max_grad_norm: 0.5
  target_update_tau: 0.05  # the cost critic's target, per minibatch step
  lr:
    actor: 3.0e-4
    critic: 3.0e-4
    cost_critic: 3.0e-4
    lagrange: 5.0e-3
