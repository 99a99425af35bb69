# GMM-SSAC and its baselines. Defaults: the paper's Table 1 on HopperVelocity.
# Override on the command line, e.g.  python recipes/sac_scvar.py algorithm=wcsac env=SafetyCarGoal1 loss.alpha=0.5 seed=3
defaults:
  - base
  - _self_

algorithm: gmm_ssac        # sac, sac_lag, wcsac, cal, gmm_ssac, gmm_sac_lag, gmm_cal, gmm_mc_cvar, gmm_mixture_cvar, gmm_max_cvar, gmm_adaptive_alpha, gmm_ssac_plus (ours)
buffer_device: cpu

loss:
  entropy_init: 1.0
  dual: null               # null: the preset's (the paper: batch); batch (Eq. 22, the paper), statewise (kappa(s) per state, on the policy's actions) or initial (kappa on the initial states' risk)
  dual_cap: 100.0          # statewise: the largest kappa(s)
  dual_warmup: 128         # statewise: updates without a dual step

collector:
  init_random_frames: 5000 # warm-up frames with uniform random actions (no updates)

replay_buffer:
  size: 1000000
  storage: memory          # memory or memmap (under the run directory)

optim:
  batch_size: 256
  utd_ratio: 1.0           # updates per collected frame
  target_update_tau: 0.005
  lr:
    actor: 3.0e-4
    critic: 1.0e-3
    cost_critic: 1.0e-3
    alpha: 3.0e-4
    lagrange: 5.0e-3
