# Paper 001, experiment 2: box assembly, three unlabeled interaction patterns (15 + 20 + 13 demos).
experiment: mixture_assembly
paper: "001 (mixture of interaction ProMPs)"
reproduces: "unsupervised clustering of interaction patterns and per-pattern robot prediction"
seed: 0
demos_per_pattern: [15, 20, 13]
n_basis: 30
# defaults: sensing: realistic  # ideal: the simulator's truth (ablation row)
# defaults: reg_covar: heldout  # or 0.05 (the old hand-picked value)
# defaults: selection: sequential  # joint: (K, reg_covar) pairs by held-out likelihood
