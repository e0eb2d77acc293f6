# A reduced campaign for about an hour on 2 cores (wbmpc campaign run campaigns/quick.yaml --out
# runs/quick --workers 2). Sized from the cost measured here (loaded machine, nice 19): about 8 s
# of CPU per 6 s run with the NMPC kept loaded, plus about 3.5 s per NMPC build (one per cell and
# worker): 22 cells x 40 runs = 880 runs, about 7,200 CPU s if no run falls early (a fall ends a
# run, so less). Commands narrower than the paper's (our walks top out near 1 m/s).
# dt 50 ms needs its derivatives compiled once first (minutes): wbmpc build --dt 0.05
name: quick
seed: 0
runs: 40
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
grids:
  - {admm_iters: [20, 50, 100, 200], inertia_pct: [0, 20, 40]}
  - {admm_iters: [20, 50, 100, 200], delay_s: [0, 0.01]}
  - {admm_iters: [20, 50, 100, 200], dt_s: [0.025, 0.05]}
  - {admm_iters: [20, 200], cbf: [false, true]}
