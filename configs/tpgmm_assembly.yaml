# Paper 003 experiment 2: the robot holds a table top while the simulated human moves it and screws
# four legs; input = sensed force/torque, P = 2 frames (leg, robot base), 12 demos, K = 5;
# learned vs constant high / low stiffness, and two unseen cases (wrong leg position / orientation).
experiment: tpgmm_assembly
paper: "003 (Rozo, Calinon, et al.): physical collaboration with TP-GMM and stiffness estimation"
reproduces: "Figs. 11-15 (stiff / compliant components, stiffness profiles per leg), the constant-stiffness comparison, timing"
seed: 0
demos_per_leg: 3
n_components: 5
