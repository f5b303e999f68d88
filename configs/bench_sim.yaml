# Simulation real-time factor (issue 22): the main 7-DoF scene (board, table, 10 parts, 1 kHz) with a
# torchprim controller (tp.PD + gravity compensation) in the loop, 1 and 8 environments; mj_step alone,
# the previous loop and torchprim.sim.ControlLoop (validation on / off), best of the repeats.
experiment: bench_sim
paper: "simulation layer"
reproduces: "benchmark: real-time factor at 1 kHz, glue per step, previous vs ControlLoop"
steps: 2000
n_envs: 8
n_parts: 10
repeats: 5
threads: 1
