# DTW / soft-DTW (issue 23): torchprim's numba kernels against dtaidistance (pip install -e '.[bench]')
# and against torchprim without numba (the torch / NumPy sweeps of before), same data, one process;
# results checked to agree before timing.
experiment: bench_dtw
paper: "paper 004 (eq. 9: phase from DTW); soft-DTW (Cuturi & Blondel 2017)"
reproduces: "performance issue 23: medians and torchprim / peer ratios, first-call compile time"
seed: 0
repeats: 7
quick:
  repeats: 2
# one thread per library for the single-thread rows (torch, hence the kernels, and dtaidistance's
# OpenMP pool); the parallel rows use parallel_threads for both
threads: 1
parallel_threads: 2
