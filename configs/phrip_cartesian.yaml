# Paper 004 Sect. 7: Cartesian target reaching around blocks, 4 configurations x 10 demos in one pHRIP,
# 12 trials released after 0.5-1.0 s; tau from the length model (eq. 16), then tuned by gradient
# descent (torchprim.tuning.PHRIPTauTuner): success rate and Table 2 for each.
experiment: phrip_cartesian
paper: "004 (pHRIP): physical human-robot interaction primitives"
reproduces: "Table 2 (DTW / RMSE of successful vs failed trials), Fig. 11; tuning issue: tau tuned by gradient descent"
seed: 0
# defaults: sensing: realistic  # ideal: the simulator's truth (ablation row)
# defaults: force_noise_var: heldout  # or 0.05 (the old hand-picked value)
# defaults: tau_convention: seconds  # paper: eq. 16 uncalibrated
# defaults: user_correction: 0.2  # s, the user's visual correction of steady errors (null: the pure spring)
demos_per_config: 10
trials_per_config: 3
n_basis: 30
alpha_s: 0.8
quick:
  demos_per_config: 3
  trials_per_config: 1
