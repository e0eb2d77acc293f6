# wbmpc stack configuration. Every key is required; units in [brackets].
# Loaded strictly by shared/config.py into frozen dataclasses (see there for each field).
mode: realtime            # realtime | lockstep (wbmpc run --mode overrides)
seed: 0
transport:
  namespace: wbmpc
  robot: humanoid
  zenoh_config: deploy/zenoh/loopback.json5
  host: 127.0.0.1
  base_port: 7447         # planner 7447, interpolator 7448, motor_sim 7449, recorder 7450, commander 7451
  acl: false              # Zenoh access control (deploy/zenoh/acl.json5); sessions authenticate by user/password
  credentials: ""         # user:password dictionary file (acl); "" = written per run by wbmpc/stack.py
lockstep:
  delay_s: 0.01           # modelled computation delay = one planner period [s]
  timeout_s: 20.0         # wall-clock wait for an expected message [s]
cpus:
  placement: "off"        # off: the kernel places every thread | auto (realtime, >= 2 CPUs): the planner's
                          # solver thread alone on the last CPU, every other thread of the stack on the others
                          # (faster planner on a quiet machine, starved when other work shares the CPUs)
motor_sim:
  kp: 50.0                # paper eq. (15) [N m/rad]
  kd: 2.0                 # [N m s/rad]
  physics_dt: 0.00005     # 20 kHz [s]
  io_dt: 0.001            # 1 kHz [s]
  fall_height: 0.35       # [m]
  fall_tilt: 1.0          # [rad]
  push_bodies: [base, left_foot, right_foot, left_lower_arm, right_lower_arm]
  setpoint_timeout_s: 0.1 # realtime: damping if no new setpoint for this long [s]
  diag_period_s: 0.2
  # realtime with windows: the 10 ticks of a window period back to back per wake-up, the state
  # published before the sleep (one wake-up per window, not per tick; see README "Real time")
  realtime_batch: true
planner:
  mode: nmpc              # nmpc (whole-body NMPC) | static (balance: the NMPC's guess and fallback)
  rate_hz: 100.0          # [Hz]
  horizon_s: 0.8          # [s]
  dt_s: 0.025             # [s]
  mu: 0.7
  min_normal_force: 5.0   # [N]
  balance:                # static balance: a_des = kp e - kd v of the base pose error to the feet
    # omega_n = 6 rad/s, zeta = 1 (kp = omega_n^2, kd = 2 zeta omega_n): faster than the
    # inverted-pendulum divergence sqrt(g / 0.66 m) = 3.9 rad/s, slow against the ~15 ms plan
    # latency (omega_n * 15 ms = 0.09 rad); kd * 0.1 m/s ~ the 1.1 m/s^2 the feet can give
    kp_position: 36.0     # [1/s^2]
    kd_position: 12.0     # [1/s]
    kp_orientation: 36.0  # [1/s^2]
    kd_orientation: 12.0  # [1/s]
  stance:
    knee: 0.7             # [rad]
    shoulder_abad: 0.15   # [rad]
    elbow: -0.6           # [rad]
  nmpc:
    qp_backend: riccati   # riccati (stagewise form, compiled Riccati-ADMM: keeps up in real time here) or osqp (paper form); --qp
    integration: semi_implicit   # or trapezoidal (paper eq. 3); see services/planner/nmpc/formulation.py
    admm_iters: 20        # fixed ADMM iterations per tick (paper: 20..200)
    init_iterations: 10   # SQP iterations on the first tick only
    osqp_rho: 0.1
    osqp_sigma: 1.0e-6
    osqp_alpha: 1.6
    osqp_scaling: 1       # OSQP Ruiz iterations, recomputed at every update (~1.2 ms for 10; D, E do the rest)
    riccati_scaling: 0    # Riccati-ADMM: Ruiz passes of a structure-keeping equilibration per QP (0: none;
                          # 1: dual residual ~2x lower after 20 iterations on recorded QPs, see README)
    riccati_precision: single   # Riccati-ADMM: the x-update's products with the factorisation in float
                          # (single: iterations ~0.83x the time of double, residuals after 20 iterations within
                          # 1 % of double's, a floor near 1e-3 for long solves) or double
    force_scale: 238.0    # QP unit of the contact forces (~ m g) [N]
    torque_scale: 20.0    # QP unit of the joint torques [N m]
    joint_velocity_scale: 1.0  # QP unit of the joint rates [rad/s]
    collision: simple     # simple: right foot vs a plane on the left foot (paper Fig. 2a); full: 19 sphere pairs (Fig. 2b); --collision
    foot_distance_min: 0.05   # [m] (simple model)
    collision_distance_scale: 0.01   # [m] full model: QP unit of the sphere distances (in metres, ADMM left 2-4 cm violations)
    collision_method: constraint  # constraint: (10) in the QP; barrier: a relaxed log barrier in the cost (Fig. 7's third way); --collision-method
    barrier_mu: 0.01      # barrier: weight of mu sum -ln h (relaxed below barrier_delta), per collision row and knot
    barrier_delta: 0.01   # [m] barrier: quadratic below this distance
    cbf: false            # control barrier function (eq. 11) on the collision rows at k = 0; --cbf / --no-cbf
    cbf_alpha1: 10.0      # [1/s]
    cbf_alpha2: 10.0      # [1/s]
    cbf_row_scale: 1.0    # the CBF rows (m/s^2) enter the QP times this x the nominal dt (3 and 10 tried: README, Fig. 7)
    command_accel: 1.0    # [m/s^2] the references ramp to the commanded planar velocity at this rate (0: a step) ...
    command_yaw_accel: 2.0  # [rad/s^2] ... and to the commanded yaw rate at this one (services/planner/nmpc/command.py)
    line_search:
      alphas: [1.0, 0.5, 0.25, 0.125]
      gamma_cost: 1.0e-6
      gamma_violation: 1.0e-6
      max_violation: 1.0e3
    weights:
      velocity: 20.0
      yaw_rate: 5.0
      height: 50.0
      roll_pitch: 20.0
      yaw: 5.0
      base_velocity: 1.0
      posture: 0.5
      joint_velocity: 0.001
      force: 1.0e-5
      torque: 1.0e-4
      torque_change: 1.0e-3
      regularization: 1.0e-6
    gait:
      period_s: 0.6
      period_min_s: 0.35  # the cycle shortens linearly with the commanded speed ...
      adapt_speed_lo: 0.5 # [m/s] ... from here
      adapt_speed_hi: 1.0 # [m/s] ... to here (shorter steps at speed: within the legs' reach)
      duty: 0.6
      heel_lead: 0.05
      toe_lag: 0.05
      swing_height: 0.07  # [m]
      min_dt_fraction: 0.3
      command_deadband: 0.02
      settle_speed: 0.1     # [m/s] a walk ends (at a foot strike) only once the base has slowed below this ...
      settle_yaw_rate: 0.2  # [rad/s] ... and its yaw rate below this (low-passed over settle_time_s)
      settle_time_s: 0.3    # [s]
      push_step: true       # standing, a push that brings the capture point near the feet's edge starts stepping in place ...
      push_step_margin: 0.02 # [m] ... nearer than this (services/planner/nmpc/capture.py)
  diag_period_s: 0.2
  delay_compensation: predict   # predict (solve from the state predicted at the plan's start) | interpolate
  delay_joint_error: carry      # predict: a joint's error to the plan is carried over the delay unchanged, or
                                # decays as under the motor PD (decay: steadier at 50 plans/s in lockstep, worse in
                                # realtime: README "The joints' error over the delay")
  delay_transport_s: 0.001      # realtime, predict: transport, added to the planner's tick estimate with the interpolator's window period [s]
  coarse:                 # realtime, nmpc: a second NMPC at a coarser knot spacing (same horizon) while the ticks are too long
    dt_s: 0.05            # [s]: N 16, about half the tick (README "A slow machine"); used only if above planner.dt_s (0: off)
    slow_tick: 0.8        # to coarse when the median fine tick is above 0.8 of the planner period (8 ms at 100 Hz) ...
    fast_tick: 0.6        # ... back when the median coarse tick times cost_ratio is below 0.6 of it ...
    cost_ratio: 2.0       # ... (wbmpc bench planner here: 3.31 ms at dt 25, 1.83 at dt 50 ms: 1.8) ...
    dwell_s: 2.0          # ... and coarse for at least this long; doubled each time fine does not last as long [s]
    dwell_max_s: 30.0     # [s]
    window: 10            # ticks in each median
    take_over_iterations: 2   # SQP iterations of the first tick after a switch (the warm start is from the other grid)
interpolator:
  fallback_kd: 2.0        # [N m s/rad]
  diag_period_s: 0.2
  hold: true              # stance hold (static balance) when plans stop; damping only once fallen
  hold_after_s: 0.06      # plan in use older than this -> blend into the hold [s]
  hold_blend_s: 0.05      # [s]
  resume_blend_s: 0.1     # [s]
  hold_update_s: 0.01     # static balance re-solved at 100 Hz while holding [s]
  hold_step: true         # capture step in the hold when the capture point stays outside the feet
  window_ticks: 20        # realtime: each setpoint message covers the next 20 plant ticks ...
  window_every_ticks: 10  # ... one per state, which motor_sim sends every 10 ticks (100 Hz): a late window is covered
recorder:
  level: light            # off | light | full (wbmpc up --record); light: <= 0.1 MB per second of stack time
  queue_size: 20000
  segment_s: 600.0        # a new .rrd segment every 10 min of stack time (0: never) ...
  segment_mb: 200.0       # ... or at 200 MB (0: no size limit)
  keep_mb: 2000.0         # keep at most 2 GB of segments, oldest deleted first (0: keep all)
  light:                  # 50 Hz state plots, 25 Hz poses, 5 Hz setpoints (realtime), 5 Hz plans, 1 Hz diag
    state_every: 20
    pose_every: 2
    setpoint_every: 20      # of the realtime windows (100 Hz; lockstep: 1 kHz setpoints, 50 Hz)
    plan_every: 20
    diag_every: 5
    trajectory_log_s: 1.0
    flush_s: 20.0         # [s] of wall time; a SIGKILL loses at most this much
  full:                   # 1 kHz state plots (realtime: 100 Hz, the states' rate), 100 Hz poses, 50 Hz setpoints (realtime), every plan and diag
    state_every: 1
    pose_every: 10
    setpoint_every: 2       # of the realtime windows (100 Hz; lockstep: 1 kHz setpoints, 500 Hz)
    plan_every: 1
    diag_every: 1
    trajectory_log_s: 0.1
    flush_s: 2.0
commands:
  vx: 1.5                 # [m/s]
  vy: 0.8                 # [m/s]
  wz: 2.0                 # [rad/s]
  height_min: 0.45        # [m]
  height_max: 0.7         # [m]
  push_force: 300.0       # [N]
  push_torque: 50.0       # [N m]
  push_duration: 2.0      # [s]
  default_height: 0.65    # [m] (nominal stance: 0.651)
