# The paper's Fig. 6 at a small size: successes, falls and self-collisions with and without the
# CBF at the first knot (simple collision model, dt 25 ms), at 20 and 200 ADMM iterations.
# wbmpc campaign run campaigns/cbf.yaml --out runs/cbf --workers 2 (a few CPU minutes)
name: cbf
seed: 0
runs: 12
duration_s: 4.0
commands:
  vx: [-1.0, 1.0]      # [m/s]
  vy: [0.0, 0.5]       # [m/s]
  wz: [0.0, 1.0]       # [rad/s]
horizon_s: 0.8
collision_tolerance_m: 0.0
defaults:
  inertia_pct: 0
  dt_s: 0.025
  delay_s: 0.01
grids:
  - {admm_iters: [20, 200], cbf: [false, true]}
