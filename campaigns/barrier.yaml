# The three ways of handling the self-collision rows in the campaign's terms (the quick campaign's
# commands and defaults): rows as constraints without and with the CBF, and the relaxed-barrier
# penalty, at 20 ADMM iterations; 20 runs of 6 s per cell, about 10 minutes on 2 cores.
# wbmpc campaign run campaigns/barrier.yaml --out runs/barrier --workers 2
name: barrier
seed: 0
runs: 20
duration_s: 6.0
commands:
  vx: [-1.0, 1.0]      # [m/s]
  vy: [0.0, 0.5]       # [m/s]
  wz: [0.0, 1.0]       # [rad/s]
horizon_s: 0.8
collision_tolerance_m: 0.0
defaults:
  admm_iters: 20
  inertia_pct: 0
  dt_s: 0.025
  delay_s: 0.01
grids:
  - {collision_method: [constraint], cbf: [false, true]}
  - {collision_method: [barrier], cbf: [false]}
