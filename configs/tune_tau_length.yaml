# Learn paper 004's tau-from-length model (eq. 16 form and a monotone network) from the simulated
# human's reaches, against the paper's fixed coefficients (torchprim tune configs/tune_tau_length.yaml).
experiment: tune_tau_length
paper: "004 (pHRIP): eq. 16, tau from the trajectory length, learned instead of fixed"
reproduces: "tuning issue: the learned tau model on held-out lengths"
seed: 0
n_demos: 120
max_epochs: 400
