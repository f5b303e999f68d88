# Learning example: a small network maps the target of a reach (the context) to a ProMP weight
# distribution (mean and Cholesky factor), trained by the trajectory negative log-likelihood through
# torchprim (ProMP.log_prob(..., weights=(mean, L))), on the main job's simulated kinesthetic
# demonstrations of the 7-DoF arm; evaluated on held-out contexts against one ProMP conditioned on
# the context.  Runner and full description: experiments/learn_context_promp.py.
#
#   torchprim run configs/learn_context_promp.yaml
#   torchprim run configs/learn_context_promp.yaml cov_head=full        # context-dependent full raw factor
#   torchprim run configs/learn_context_promp.yaml "split_seeds=[0]" --quick
experiment: learn_context_promp
paper: "torchprim issue 22: module import in learning code (context -> ProMP by the trajectory likelihood)"
reproduces: "held-out trajectory RMSE, end-point error and NLL: network vs conditioning one ProMP on the context"
seed: 0                     # the demonstrations
split_seeds: [0, 1, 2, 3, 4]   # train / validation / held-out splits (and network inits)
n_contexts: 200             # reaches, one target each, in a box in front of the arm
n_test: 40
n_val: 20
n_steps: 20                 # samples per reach (by time over its own duration)
n_basis: 8                  # per joint: 56 weights
cov_reg: 1.0e-3
target_offset: [0.15, 0.0, -0.12]   # m, box centre from the home end-effector position
target_box: [0.10, 0.20, 0.10]      # m, half-widths
sim_dt: 0.002
via_noise: 1.0e-6           # the baselines' end-point via-point variance
ik_baseline: true
hidden: 64
cov_head: diagonal          # diagonal | full: the context-dependent part of the raw Cholesky factor
steps: 1500
batch_size: 16
lr: 1.0e-2
weight_decay: 0.0
eval_every: 20
quick:
  split_seeds: [0]
  n_contexts: 24
  n_test: 6
  n_val: 4
  n_steps: 16
  n_basis: 4
  duration: 0.6
  hold: 0.1
  sim_dt: 0.004
  hidden: 16
  steps: 120
  batch_size: 14
  eval_every: 10
  ik_baseline: false
  plot_contexts: 2
