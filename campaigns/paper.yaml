# The paper's simulation study (Khazoom et al., section III) at full size: 500 runs of 6 s per
# point, constant random commands over the paper's ranges, ADMM iterations 20..200 against the
# plant's inertia error (+-10..40 %), the knot spacing (20..50 ms at a 0.8 s horizon) and the
# computation delay, the CBF. 70 cells x 500 runs = 35,000 runs: days of CPU on one machine; spread it over a
# cluster: wbmpc campaign run campaigns/paper.yaml --out runs/paper --ray HEAD:PORT
# Not in it yet: delay "measured" (the runner rejects it). The CBF grid is the paper's Fig. 6
# (simple collision model, with and without the CBF at the first knot).
# dt 20, 40 and 50 ms need their derivatives compiled once per node: wbmpc build --dt 0.02 0.04 0.05
name: paper
seed: 0
runs: 500
duration_s: 6.0
commands:
  vx: [-3.0, 3.0]      # [m/s]
  vy: [0.0, 2.0]       # [m/s]
  wz: [0.0, 5.0]       # [rad/s]
horizon_s: 0.8
collision_tolerance_m: 0.0
defaults:
  inertia_pct: 0
  dt_s: 0.025
  delay_s: 0
grids:
  - {admm_iters: [20, 40, 60, 80, 100, 150, 200], inertia_pct: [0, 10, 20, 30, 40]}
  - {admm_iters: [20, 40, 60, 80, 100, 150, 200], dt_s: [0.02, 0.025, 0.04, 0.05]}
  - {admm_iters: [20, 40, 60, 80, 100, 150, 200], delay_s: [0, 0.01]}
  - {admm_iters: [20, 40, 60, 80, 100, 150, 200], cbf: [false, true]}
