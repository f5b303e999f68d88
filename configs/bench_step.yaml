# Per-control-step latency (issue 22): ProMP.conditioner, GMR with stiffness blending, the model-free grid
# controller, one DMP rollout, the hybrid force/motion step and the observer step; p50 / p99 on one thread,
# validation on / off, eager / torch.compile (inductor; fullgraph tried first), against gmr's single query
# and movement_primitives' ProMP conditioning in the same run. The full run compiles six calls (minutes).
experiment: bench_step
paper: "issue 22 (a 1 kHz control step)"
reproduces: "benchmark: per-step p50 / p99, validation on / off, eager / compiled, the peers"
seed: 0
calls: 2000
threads: 1
compile: true
