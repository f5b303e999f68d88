# Paper 001, experiment 1: pointing at a table target around a pole (28 demos, leave-one-out).
experiment: mixture_pole
paper: "001 (mixture of interaction ProMPs)"
reproduces: "the single Gaussian averages the left/right modes and crosses the pole; the mixture does not"
seed: 0
n_demos: 28
# defaults: sensing: realistic  # ideal: the simulator's truth (ablation row)
# defaults: reg_covar: heldout  # or 0.05 (the old hand-picked value)
# defaults: selection: sequential  # joint: (K, reg_covar) pairs by held-out likelihood
