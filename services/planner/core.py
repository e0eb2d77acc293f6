"""Planner core: which planner runs, and which velocity command applies at a given time (pure)."""
from __future__ import annotations

import bisect
import dataclasses

from shared.config import PlannerConfig
from shared.errors import WbmpcError
from shared.messages import Plan, State, VelocityCommand


class CommandBook:
    """Velocity commands by the simulated time from which they apply.

    ``t_apply_ns == 0`` means "on receipt": such a command applies from the next planner tick.
    Commands with the same apply time: the later one (by arrival) wins.
    """

    def __init__(self, default: VelocityCommand):
        self._times: list[int] = [0]
        self._cmds: list[VelocityCommand] = [default]
        self.received = 0

    @classmethod
    def standing(cls, height: float) -> "CommandBook":
        """The book every planner starts with: stand (zero velocity) at ``height`` [m] from t = 0."""
        return cls(VelocityCommand(seq=0, t_ns=0, t_apply_ns=0, vx=0.0, vy=0.0, wz=0.0, height=height))

    def add(self, cmd: VelocityCommand, now_ns: int) -> None:
        t = cmd.t_apply_ns if cmd.t_apply_ns > 0 else now_ns
        i = bisect.bisect_right(self._times, t)
        self._times.insert(i, t)
        self._cmds.insert(i, cmd)
        self.received += 1

    def at(self, t_ns: int) -> VelocityCommand:
        i = bisect.bisect_right(self._times, t_ns) - 1
        return self._cmds[max(i, 0)]


def make_planner(cfg: PlannerConfig, delay_s: float | None = None, nmpc=None, wait_s: float = 0.0,
                 motor_gains: tuple[float, float] | None = None):
    """The planner object for ``cfg.mode``: has ``plan(state, command) -> Plan``.

    ``delay_s``: the expected delay of a plan (lockstep: ``lockstep.delay_s``); None in realtime,
    where ``delay_compensation: predict`` estimates it from the planner's own tick times plus
    ``cfg.delay_transport_s`` and ``wait_s`` (up to how long a plan that came waits before the
    interpolator takes it: one window period, ``shared.config.plan_wait_s``); there, with
    ``planner.coarse.dt_s`` above ``planner.dt_s``, the NMPC is a ``nmpc.coarse.SwitchingNmpc`` (fine and coarse).
    ``nmpc``: an ``Nmpc`` already built for ``cfg`` to reuse (it is reset here: it plans as a new one),
    for batch runs that keep the NMPC loaded (``wbmpc campaign``).
    ``motor_gains``: (kp, kd) of the plant's motor PD (``motor_sim``), which the prediction's joint
    error model needs (``delay_joint_error: decay``)."""
    if cfg.mode == "static":
        from services.planner.static_balance import StaticBalance
        sb = StaticBalance(cfg)

        class _Static:
            mode = "static"

            def plan(self, state: State, command: VelocityCommand) -> Plan:
                return sb.plan(state)

            def reset(self) -> None:
                sb.reset()
        return _Static()
    if cfg.mode == "nmpc":
        from services.planner.nmpc.solver import Nmpc
        if nmpc is not None and nmpc.cfg != cfg:
            raise WbmpcError("make_planner: the NMPC to reuse was built for another planner config")
        solver = nmpc.reset() if nmpc is not None else Nmpc(cfg)
        if delay_s is None and cfg.coarse.dt_s > cfg.dt_s and nmpc is None:
            # realtime: the coarser NMPC for while the ticks are too long (in lockstep a tick's
            # duration changes nothing, and the plans must not depend on the host's speed)
            from services.planner.nmpc.coarse import CoarseSwitch, SwitchingNmpc
            coarse = Nmpc(dataclasses.replace(cfg, dt_s=cfg.coarse.dt_s))
            solver = SwitchingNmpc(solver, coarse, CoarseSwitch(cfg.coarse, 1.0 / cfg.rate_hz),
                                   cfg.coarse.take_over_iterations)
        if cfg.delay_compensation == "predict":
            from services.planner.predict import DelayEstimate, JointTracking, PredictivePlanner
            est = None if delay_s is not None else DelayEstimate(1.0 / cfg.rate_hz, cfg.delay_transport_s + wait_s)
            tracking = None
            if cfg.delay_joint_error == "decay":
                if motor_gains is None:
                    raise WbmpcError("make_planner: planner.delay_joint_error 'decay' needs the motor PD's "
                                     "gains (motor_gains=(motor_sim.kp, motor_sim.kd))")
                tracking = JointTracking.at_stance(cfg.stance, *motor_gains)
            return PredictivePlanner(solver, delay_s or 0.0, est, tracking)
        return solver
    raise WbmpcError(f"unknown planner mode {cfg.mode!r}; valid modes: static, nmpc")
