# A reduced campaign for about an hour on 2 cores (wbmpc campaign run campaigns/quick.yaml --out
# runs/quick --workers 2). 22 cells x 30 runs = 660 runs; measured here (2026-12-21, a slow moment
# of the host): 8,170 CPU s, 1 h 12 min on 2 workers, 7-21 s of CPU per 6 s run from 20 to 200 ADMM
# iterations with the NMPC kept loaded (a fall ends a run early). Commands narrower than the
# paper's (our walks top out near 1 m/s).
# dt 50 ms needs its derivatives compiled once first (about a minute here): wbmpc build --dt 0.05
name: quick
seed: 0
runs: 30
duration_s: 6.0
commands:
  vx: [-1.0, 1.0]      # [m/s]
  vy: [0.0, 0.5]       # [m/s]
  wz: [0.0, 1.0]       # [rad/s]
horizon_s: 0.8
collision_tolerance_m: 0.0
defaults:
  inertia_pct: 0
  dt_s: 0.025
  delay_s: 0.01        # one planner period, the stack's lockstep default
  cbf: true            # the ADMM / inertia / dt / delay grids with the CBF on: without it the
                       # simple model's 5 cm is lost in nearly every run (campaigns/cbf.yaml:
                       # 0 / 12 at 20 and at 200 iterations), which would leave nothing to compare
grids:
  - {admm_iters: [20, 50, 100, 200], inertia_pct: [0, 20, 40]}
  - {admm_iters: [20, 50, 100, 200], delay_s: [0, 0.01]}
  - {admm_iters: [20, 50, 100, 200], dt_s: [0.025, 0.05]}
  - {admm_iters: [20, 200], cbf: [false, true]}
