# Fit a ProMP and a DMP to your own recordings: leave-one-out prediction errors, a via-point, plots.
# Runner and full description: experiments/fit_demos.py.
#
#   torchprim run configs/fit_demos.yaml                          # the generated example (path: null)
#   torchprim run configs/fit_demos.yaml path=my_recordings       # a folder of CSVs: t,x [m],y [m] ...
#   torchprim run configs/fit_demos.yaml path=take1.bag \
#       'load={topics: [/joint_states], segment: {threshold: 0.3, channels: [j1, j2], min_duration: 0.3}}'
experiment: fit_demos
paper: "ProMP (Paraschos et al. 2013) and DMP (Ijspeert et al. 2013) fitted to user recordings"
reproduces: "leave-one-out prediction errors (ProMP conditioned on the first 20 % vs DMP given goal and duration)"
seed: 0

# Where the demonstrations are: a folder of CSVs (one file per demo, a header naming the channels,
# units in brackets, a time column t / time / timestamp ...), one .csv with a `demo` column, .npz /
# .pt, a LASA .mat, a ROS 1 .bag or a ROS 2 bag folder.  A relative path is taken from the folder
# you run in.  null: generate a small example (noisy 2-D reaches with uneven timestamps, written as
# a folder of CSVs to <run folder>/example_recordings/ and read back with torchprim.data.load).
path: null

# Options passed to torchprim.data.load, e.g.
#   CSV:  {time_column: stamp, time_unit: ms, drop_nan: true}
#   bags: {topics: [/joint_states], segment: {threshold: 0.3, channels: [j1, j2], min_duration: 0.3}}
load: {}

channels: null        # names / shell patterns to use, e.g. [x, y] or ["q*"]; null: every channel
max_demos: null       # use only the first N demos
n_basis: 12           # ProMP bases per channel
cov_reg: 1.0e-3       # ProMP: relative weight-covariance regulariser (few demos still give a movable prior)
dmp_n_basis: 20       # DMP bases per channel
derivative_window: null   # s, Savitzky-Golay window for the DMP's targets; null: max(0.1 s, 6 samples)
observe_fraction: 0.2 # LOO: the ProMP is conditioned on the held-out demo up to this phase
max_observed: 40      # ... on at most this many of those samples (evenly picked)
noise: null           # LOO observation variance [unit^2]; null: the fitted ProMP's per-channel noise
eval_points: 50       # LOO errors at this many phases in [observe_fraction, 1]
via_point:
  phase: 0.5          # null: no via-point
  values: null        # one per channel, in its unit; null: the prior mean + sigmas std along the
                      # prior's main direction of variation at that phase
  sigmas: 1.5
  noise: null         # variance; null: 1e-6 of the prior variance there
example_demos: 10     # path: null only
quick:
  max_demos: 4
  n_basis: 8
  dmp_n_basis: 10
  eval_points: 20
  example_demos: 5
