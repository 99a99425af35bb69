# GMM-SSAC and its baselines. Defaults: the paper's Table 1 on HopperVelocity.
# Override on the command line, e.g.  python recipes/sac_scvar.py algorithm=wcsac env=SafetyCarGoal1 loss.alpha=0.5 seed=3
defaults:
  - base
  - _self_

algorithm: gmm_ssac        # sac, sac_lag, sac_pid, wcsac, cal, gmm_ssac, gmm_sac_lag, gmm_cal, gmm_mc_cvar, gmm_mixture_cvar, gmm_max_cvar, gmm_adaptive_alpha, gmm_ssac_plus (ours), gmm_ssac_measured (ours)
buffer_device: cpu

loss:
  entropy_init: 1.0
  target_entropy: null     # SAC's entropy target: a number, auto (TorchRL's, -dim(A)) or null: the preset's (gmm_ssac_measured: -2 dim(A)), else auto
  dual: null               # null: the preset's (the paper: batch); batch (Eq. 22, the paper), statewise (kappa(s) per state, on the policy's actions) or initial (kappa on the initial states' risk)
  dual_cap: 100.0          # statewise: the largest kappa(s)
  dual_warmup: 128         # statewise: updates without a dual step
  dual_signal: null        # what drives the multiplier; null: the preset's (the paper's: critic, Eq. 22 on replay pairs); episode_cost (OmniSafe's SAC-Lag), pid (PID Lagrangian), episode_risk or pid_risk (ours: the two on the preset's risk) on the last dual_window training episodes' costs against D
  dual_window: null        # measured signals: N finished training episodes; null: the preset's (gmm_ssac_measured: 5), else 10 (OmniSafe)
  dual_warmup_frames: 0    # measured signals: frames before lambda moves (OmniSafe's ~200k is beyond a 100k budget)
  normalize_actor: null    # divide the actor's loss by 1 + its coefficient (OmniSafe, FSRL, SafePO); null: the preset's
  nonnegative_target: null # clamp a TD cost critic's bootstrapped cost-to-go at 0 (ours); null: the preset's, else on exactly with a measured dual_signal
  actor_risk: null         # the risk whose gradient the actor follows while the dual reads the preset's: constraint (the paper) or a risk name, e.g. mixture_cvar or cvar_bound (the CVaR bound at d); null: the preset's (gmm_ssac_measured: cvar_bound)
  measured_actor_risk: null # a measured lambda beside kappa(s): the risk whose gradient lambda's share of the penalty follows (kappa(s)'s: actor_risk); null: the preset's (gmm_ssac_measured: expectation), else actor_risk's
  statewise_threshold: null # statewise: what kappa(s) holds each state's risk to: per_step (d, Eq. 19) or cost_limit (D: no state's tail cost-to-go above the episode's limit); null: the preset's (gmm_ssac_measured: cost_limit), else per_step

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
