# Gradient-based tuning of DMP gains and tau (torchprim tune configs/tune_dmp.yaml): demonstrations
# from a hidden DMP (K = 120, tau = 0.7); start from paper 004's hand-picked K = 80, tau = 0.35.
experiment: tune_dmp
paper: "004 (pHRIP): its hand-picked DMP parameters, learned instead"
reproduces: "tuning issue: recovery of known DMP parameters by gradient descent through the rollout"
seed: 0
tune: [alpha, tau]
critical_damping: true
loss: mse
optimizer: lbfgs
lr: 0.5
max_epochs: 30
batch_size: 32
patience: 10
accelerator: cpu
devices: 1
strategy: auto
