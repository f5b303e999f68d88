# torchprim against the NumPy peer libraries (pip install -e '.[bench]'), same data, one process:
# DTW (dtaidistance), GMM EM (scikit-learn, gmr), GMR (gmr), ProMP and DMP (movement_primitives),
# at the papers' sizes and 100x larger; results checked to agree before timing.
experiment: bench_peers
paper: "papers 000-004 (the operations they use)"
reproduces: "performance issue: medians and torchprim / peer ratios"
seed: 0
repeats: 7
quick:
  repeats: 2
# one thread per library (torch and the peers' BLAS / OpenMP pools): two libraries' default pools
# in one process contend for the 2 cores and made timings vary up to 5x (0: the libraries' defaults)
threads: 1
