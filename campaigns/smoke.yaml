# The smoke campaign of the test suite (tests/test_campaign.py): 4 runs of 1 s, two ADMM levels
# and two inertia levels, one run per cell. wbmpc campaign run campaigns/smoke.yaml --out runs/smoke
name: smoke
seed: 7
runs: 1
duration_s: 1.0
commands:
  vx: [0.2, 0.5]
  vy: [0.0, 0.2]
  wz: [0.0, 0.5]
grids:
  - {admm_iters: [10, 20], inertia_pct: [0, 20]}
