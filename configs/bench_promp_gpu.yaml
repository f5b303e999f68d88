# GPU batch sizes: one million ProMP conditionings in one call on CUDA (skipped where there is no
# CUDA device: torchprim bench says so); the Python-loop baseline is timed on 10,000 and scaled.
experiment: bench_promp
paper: "paper 001 sizes (box assembly: 48 demos, 30 bases) on a 7-DoF arm"
reproduces: "benchmark: 10^6 batched conditionings on CUDA (peak device memory reported)"
device: cuda
n_conditionings: 1000000
loop_max: 10000
loop_repeats: 1
quick:
  n_conditionings: 100000
  loop_max: 200
