"""Safe hold: what the interpolator sends when plans stop coming (pure: numpy, Pinocchio, OSQP).

When the plan in use is older than ``interpolator.hold_after_s`` (planner killed, hung, or every
plan rejected), the setpoint is blended from the last plan (still evaluated forward in time, open
loop) into a stance hold over ``hold_blend_s``, and back into the plans over ``resume_blend_s``
once a fresh plan is in hand. The blend weight w is a smoothstep of a linear ramp, so q_des,
qd_des and tau_ff move continuously (no torque jump) on the way in and out.

The hold is the planner's static balance (``services/planner/static_balance.py``): joint targets
at the nominal stance, feed-forward torques of the whole-body inverse dynamics with the contact
forces that balance a PD on the base pose relative to the feet. It is computed ahead of time at
the nominal stance (so the first hold tick needs no solve), then re-solved from the measured state
every ``hold_update_s`` (~1 ms a solve) while the hold has any weight: the base feedback is what
keeps the stance up (without ankle roll the frontal plane is an unstable four-bar linkage held by
the hip ab/ad PD alone, see static_balance.py), so constant gravity torques would not do.

A planner that is alive but slower than 1 / ``hold_after_s`` (~16 Hz) makes every plan go stale
before the next one starts. Following each new plan again would switch the robot between its
plans and the stance several times a second (a walk then falls within ~3 s, measured at 5-12.5
Hz), so once a plan went stale the hold is left only after ``RESUME_AFTER_PLANS`` plans in a row
that each started within ``hold_after_s`` of the one before: a slow planner blends the robot into
the stance and keeps it there; a restarted or recovered planner at its rate takes over after a few
of its periods.

A walk stopped by a dead planner can carry more momentum than the stance can brake: the capture
point (``shared.robot.capture``) stays outside the feet. With ``hold_step``, 0.2 s into
the full hold such a state starts one :class:`CaptureStep`: the rear foot swings to where the
capture point will be when it lands, and the hold goes on over the new feet.

Damping (kp = 0) stays the last resort: once the state says the robot fell.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.config import StackConfig
from shared.errors import ConfigError
from shared.messages import State
from shared.robot.capture import CapturePoint
from shared.robot.layout import NJ, POSITION_LOWER, POSITION_UPPER
from shared.robot.stance import nominal_qpos


#: plans in a row, each starting within hold_after_s of the one before, that end a hold entered
#: because the plan in use went stale
RESUME_AFTER_PLANS = 3


def smoothstep(r: float) -> float:
    r = min(max(r, 0.0), 1.0)
    return r * r * (3.0 - 2.0 * r)


@dataclass(frozen=True)
class HoldTarget:
    q: np.ndarray        #: (18,) joint targets [rad]
    tau: np.ndarray      #: (18,) feed-forward torques [N m]


class StanceHold:
    """The static-balance stance hold and the blend ramp between it and the plans."""

    def __init__(self, cfg: StackConfig):
        from services.planner.static_balance import StaticBalance

        ic = cfg.interpolator
        if not (ic.hold_after_s > 0 and ic.hold_blend_s >= 0 and ic.resume_blend_s >= 0 and ic.hold_update_s > 0):
            raise ConfigError(f"interpolator: hold_after_s ({ic.hold_after_s}) and hold_update_s "
                              f"({ic.hold_update_s}) must be positive, the blends non-negative")
        if ic.hold_after_s + ic.hold_blend_s >= cfg.planner.horizon_s:
            raise ConfigError(f"interpolator: hold_after_s + hold_blend_s = {ic.hold_after_s + ic.hold_blend_s} s "
                              f"must be shorter than the plans' horizon {cfg.planner.horizon_s} s "
                              f"(the last plan is blended out before it ends)")
        self.after_ns = int(round(ic.hold_after_s * 1e9))
        self.blend_in_s = ic.hold_blend_s
        self.blend_out_s = ic.resume_blend_s
        self.update_ns = int(round(ic.hold_update_s * 1e9))
        # when the desired base wrench is out of reach (stopping a walk: the deceleration and the
        # pitch-back moment together ask for a centre of pressure beyond the feet), keep the
        # moments and give up some of the deceleration: a torso that keeps pitching falls, a base
        # that drifts a few centimetres does not
        self.balance = StaticBalance(cfg.planner, wrench_weights=(1e4, 1e6))
        self.legs = LegTargets(self.balance)
        self.capture = CapturePoint() if ic.hold_step else None
        self.step: CaptureStep | None = None   #: the capture step under way
        self.steps = 0                         #: capture steps started
        self._full_since: int | None = None    #: when the hold last reached full weight
        self._steps_this_hold = 0
        q0 = nominal_qpos(cfg.planner.stance)
        self.nominal = self._stance(State(seq=0, t_ns=0, q=q0, v=np.zeros(len(q0) - 1), fell=False))
        self.target = self.nominal
        self.r = 1.0                       #: ramp: 0 on the plans, 1 in the hold (starts held)
        self._t_last: int | None = None
        self._t_solve = -1
        self._prev: HoldTarget | None = None
        self.entries = 0
        self.solves = 0
        self._plan_start: int | None = None   #: start of the newest plan seen by ``fresh``
        self.cadence = 0                      #: plans in a row within after_ns of the previous one
        self.probation = False                #: a plan went stale; resume needs a healthy cadence

    def _solve(self, state: State) -> HoldTarget:
        """The hold's target from ``state``: the capture step's while one is under way (one per
        entry into the hold, started ``STEP_AFTER_NS`` into the full hold if the capture point is
        outside the feet by more than ``STEP_MARGIN``), else the stance's."""
        t = state.t_ns
        if self.r < 1.0:
            self._full_since, self._steps_this_hold = None, 0
        elif self._full_since is None:
            self._full_since = t
        if self.capture is not None and self.step is None and self._full_since is not None \
                and self._steps_this_hold == 0 and t - self._full_since >= STEP_AFTER_NS:
            self.step = CaptureStep.start(state, self.capture, self.legs, self.balance)
            if self.step is not None:
                self.steps += 1
                self._steps_this_hold += 1
        if self.step is not None:
            out = self.step.target(state, t + self.update_ns, self.legs, self.balance, self.capture)
            if out is not None:
                return out
            self.step = None                   # landed: the stance hold over the new feet
        return self._stance(state)

    def _stance(self, state: State) -> HoldTarget:
        p = self.balance.plan(state)
        q = p.q[0, 6:].copy()
        q[_LEGS] = self.legs.targets(state, self.balance)
        return HoldTarget(q, p.tau[0].copy())

    def fresh(self, plan_start_ns: int | None, t_ns: int) -> bool:
        """Is the plan in use, which started at ``plan_start_ns``, to be followed at ``t_ns``? It
        must be recent (at most ``hold_after_s`` old); after a plan went stale, also the plans'
        cadence must be back (``RESUME_AFTER_PLANS`` in a row within ``hold_after_s`` of each other)."""
        if plan_start_ns is None:
            return False
        if plan_start_ns != self._plan_start:            # a new plan in use: the cadence
            gap = None if self._plan_start is None else plan_start_ns - self._plan_start
            self.cadence = self.cadence + 1 if gap is not None and 0 < gap <= self.after_ns else 0
            self._plan_start = plan_start_ns
        if t_ns - plan_start_ns > self.after_ns:
            self.probation = True
            return False
        if self.probation and self.cadence >= RESUME_AFTER_PLANS:
            self.probation = False
        return not self.probation

    def weight(self, fresh: bool, t_ns: int, stale_since_ns: int | None = None) -> float:
        """Advance the ramp to ``t_ns`` towards the plans (``fresh``) or the hold; the hold's weight.

        ``stale_since_ns``: when the plan in use stopped being fresh. The ramp towards the hold
        counts only the time since then, so a tick that comes late (states skipped by a starved
        interpolator) across that instant does not credit its fresh part to the blend."""
        dt_ns = 0 if self._t_last is None else max(0, t_ns - self._t_last)
        if not fresh and stale_since_ns is not None:
            dt_ns = min(dt_ns, max(0, t_ns - stale_since_ns))
        dt = dt_ns * 1e-9
        self._t_last = t_ns
        was_on_plans = self.r == 0.0
        if fresh:
            self.r = max(0.0, self.r - dt / self.blend_out_s) if self.blend_out_s > 0 else 0.0
        else:
            self.r = min(1.0, self.r + dt / self.blend_in_s) if self.blend_in_s > 0 else 1.0
            if was_on_plans and self.r > 0.0:
                self.entries += 1
        return smoothstep(self.r)

    def hold_target(self, state: State, t_ns: int | None = None, solve: bool = True) -> HoldTarget:
        """The hold, re-solved from ``state`` every ``hold_update_s`` and ramped linearly from one
        solve to the next over that period (no step in the torques at the solves). ``t_ns``: the
        tick it is for (default the state's); ``solve=False``: a tick ahead, from the solves made."""
        t = state.t_ns if t_ns is None else t_ns
        if solve and (self._t_solve < 0 or state.t_ns - self._t_solve >= self.update_ns
                      or state.t_ns < self._t_solve):
            fresh_start = self._t_solve < 0 or state.t_ns - self._t_solve >= 2 * self.update_ns
            self._prev = self.target if not fresh_start else None
            self._t_solve = state.t_ns
            self.target = self._solve(state)
            self.solves += 1
        if self._prev is None:
            return self.target
        a = min(1.0, max(0.0, (t - self._t_solve) / self.update_ns))
        return HoldTarget((1 - a) * self._prev.q + a * self.target.q, (1 - a) * self._prev.tau + a * self.target.tau)


_LEGS = np.r_[0:5, 9:14]      #: leg joints in the layout (left 0..4, right 9..13)
_GROUND = 0.01                #: a foot whose lowest contact point is below this is down [m]

# The capture step (lockstep, 0.4 m/s walks, planner killed at 8 times 75 ms apart, 20 ms delay:
# with the stance alone the capture point 0.3 s into the hold was 0.3-2.9 cm inside the feet for
# the 7 walks that stopped and 2.3 cm outside for the one that fell)
STEP_AFTER_NS = 200_000_000   #: the capture point is checked this long into the full hold [ns]
STEP_MARGIN = -0.015          #: a step if it is further outside the feet than this [m]
STEP_DURATION_S = 0.25        #: swing time [s]
STEP_HEIGHT = 0.05            #: swing height [m]
STEP_AHEAD = 0.0              #: the swing foot's centre lands this far beyond the capture point,
                              #: along the offset the step started with [m] (0: its heel-toe line
                              #: spans the capture point; 7 cm put the heels' line ahead of the CoM)
STEP_OUT = 0.02               #: and this far outwards, away from the standing foot [m]
STEP_WIDTH_MIN = 0.14         #: its side distance from the standing foot: at least [m]
STEP_WIDTH_MAX = 0.50         #: and at most [m] (0.28 left the capture point beyond the feet)
RETARGET_UNTIL = 0.8          #: the goal follows the predicted capture point until this part of the swing


class CaptureStep:
    """One step of the hold when braking in the stance is not enough (a walk stopped by a dead
    planner): the capture point still outside the feet by more than ``STEP_MARGIN``
    ``STEP_AFTER_NS`` into the full hold. The foot the capture point lies beyond sideways swings (the
    rear one along the capture offset when it lies between them: a realtime try with the feet
    4 cm apart stepped with the left one while the body fell to the right, and fell), in
    ``STEP_DURATION_S``, parallel to the other foot, towards where the capture point will be when it
    lands: on one foot the capture point runs away from that foot, xi(t) = p + (xi - p) e^(omega t)
    (measured: a goal fixed at the start let the body fall sideways onto the swing side, 0.8 m/s in
    the swing), so the goal is re-aimed at every solve until ``RETARGET_UNTIL`` of the swing. The
    other foot carries the robot meanwhile (the balance with the swing foot's contacts unloaded,
    damping the base's velocity); the leg targets are the inverse kinematics of the swing foot's path
    (a raised cosine of ``STEP_HEIGHT``) from the measured base. The step ends when the swing foot is
    down after its swing time; the stance hold then balances over the new feet."""

    def __init__(self, foot: int, t0_ns: int, start: np.ndarray, yaw: float, u: np.ndarray, side: float):
        self.foot, self.t0_ns = foot, t0_ns          #: swing foot (0 left, 1 right), start time
        self.start, self.yaw = start, yaw            #: its xy at the start; both feet's yaw
        self.u, self.side = u, side                  #: capture offset direction; +1: swing foot on the left
        self.goal = start

    def _retarget(self, xi: np.ndarray, base_z: float, g: float, feet, legs_z: float, remaining_s: float) -> None:
        """The goal from the capture point ``xi`` now (it moves during the swing: the body falls
        towards the swing foot's side while one foot carries it)."""
        stand = 1 - self.foot
        ps = feet[stand].translation[:2]
        # on one foot the capture point runs away from it: xi(t) = p + (xi - p) e^(omega t); the goal
        # is where it will be at the landing
        omega = np.sqrt(g / max(base_z - legs_z, 0.3))   # base height ~ CoM's
        xi = ps + (xi - ps) * np.exp(omega * max(0.0, remaining_s))
        left = np.array([-np.sin(self.yaw), np.cos(self.yaw)])
        goal = xi + STEP_AHEAD * self.u + self.side * STEP_OUT * left
        d = (goal - ps) @ left
        w = float(np.clip(self.side * d, STEP_WIDTH_MIN, STEP_WIDTH_MAX))
        self.goal = goal + left * (self.side * w - d)

    @classmethod
    def start(cls, state: State, capture, legs, balance) -> "CaptureStep | None":
        q, v = balance.measured(state)
        xi, margin, offset = capture.pinocchio(q, v)
        if margin >= STEP_MARGIN or not np.linalg.norm(offset) > 0:
            return None
        feet, down = legs.feet(q, balance)
        if not all(down):
            return None
        u = offset / np.linalg.norm(offset)
        yaw = float(np.arctan2(feet[0].rotation[1, 0] + feet[1].rotation[1, 0],
                               feet[0].rotation[0, 0] + feet[1].rotation[0, 0]))
        left = np.array([-np.sin(yaw), np.cos(yaw)])
        side_of = [float(feet[i].translation[:2] @ left) for i in (0, 1)]
        x_side = float(xi @ left)
        if x_side > max(side_of) or x_side < min(side_of):
            # the capture point beyond a foot sideways: that foot steps (on the other one the body
            # falls away from it, towards the capture point's side)
            swing = int(np.argmax(side_of)) if x_side > max(side_of) else int(np.argmin(side_of))
        else:                                   # between the feet: the rear foot along the offset
            swing = int(np.argmin([float(feet[i].translation[:2] @ u) for i in (0, 1)]))
        stand = 1 - swing
        ps, pw = feet[stand].translation[:2], feet[swing].translation[:2]
        yaw = float(np.arctan2(feet[stand].rotation[1, 0], feet[stand].rotation[0, 0]))
        side = 1.0 if (pw - ps) @ np.array([-np.sin(yaw), np.cos(yaw)]) > 0 else -1.0
        step = cls(swing, state.t_ns, pw.copy(), yaw, u, side)
        step._retarget(xi, float(q[2]), capture.g, feet, legs.z_foot, STEP_DURATION_S)
        return step

    def target(self, state: State, t_ns: int, legs, balance, capture) -> HoldTarget | None:
        """The hold's target at ``t_ns`` during the step; None once the swing foot is down again
        after its swing time."""
        s = (t_ns - self.t0_ns) * 1e-9 / STEP_DURATION_S
        q_pin, v_pin = balance.measured(state)
        feet, down = legs.feet(q_pin, balance)
        if s >= 1.0 and down[self.foot]:
            return None
        if s < RETARGET_UNTIL:
            xi, _, _ = capture.pinocchio(q_pin, v_pin)
            self._retarget(xi, float(q_pin[2]), capture.g, feet, legs.z_foot, (1.0 - s) * STEP_DURATION_S)
        a = smoothstep(s)
        xy = (1 - a) * self.start + a * self.goal
        z = legs.z_foot + 0.5 * STEP_HEIGHT * (1.0 - np.cos(2.0 * np.pi * min(s, 1.0)))
        support = np.ones(4, dtype=bool)
        support[2 * self.foot:2 * self.foot + 2] = False
        r = balance.solve(q_pin, v_pin, feedback=True, support=support, hold_position=False)
        q = balance.q_joints.copy()
        q[_LEGS] = legs.swing_targets(q_pin, feet, self.foot, xy, z, self.yaw)
        return HoldTarget(q, r.tau.copy())


class LegTargets:
    """Leg joint targets of the hold: the base at the static balance's reference over the feet, the
    feet where they are (a foot in the air: at its nominal place beside the other, on the ground).

    The nominal stance's joint angles only fit feet side by side; a hold entered mid-stride has the
    feet a step apart, and PD targets at the nominal angles would then fight the closed chain
    through the ground and tip the torso (measured: pitching ~60 deg in 0.7 s at a 12 cm stagger).
    So the leg targets come from inverse kinematics: per leg, the 5 joints that put its foot frame
    at the target relative to the reference base pose (position, and the foot's yaw and pitch;
    its roll about the heel-toe line is the passive pivot and left free), a few Gauss-Newton steps
    from the measured angles.
    """

    def __init__(self, balance, iterations: int = 4):
        import pinocchio as pin

        self.pin = pin
        self.b = balance
        self.model = balance.model
        self.data = self.model.createData()
        self.iterations = iterations
        self.foot = [self.model.getFrameId("left_foot"), self.model.getFrameId("right_foot")]
        self.cols = [6 + np.r_[0:5], 6 + np.r_[9:14]]
        q_nom = balance.pinocchio_q(nominal_qpos(balance.cfg.stance))
        pin.framesForwardKinematics(self.model, self.data, q_nom)
        L, R = (self.data.oMf[f].copy() for f in self.foot)
        self.z_foot = float(L.translation[2])            #: foot frame height with the foot down [m]
        self.rel = [R.inverse() * L, L.inverse() * R]     #: nominal left in right, right in left

    def _contacts(self, q: np.ndarray, balance) -> tuple[np.ndarray, list[bool]]:
        """Forward kinematics of Pinocchio ``q``: the contact points (4, 3, ``CONTACTS`` order) and
        whether each foot (left, right) is down."""
        self.pin.framesForwardKinematics(self.model, self.data, q)
        pts = np.array([self.data.oMf[f].translation for f in balance._frame_ids])
        return pts, [bool(pts[0:2, 2].min() < _GROUND), bool(pts[2:4, 2].min() < _GROUND)]

    def feet(self, q: np.ndarray, balance) -> tuple[list, list[bool]]:
        """The foot frames (left, right) of Pinocchio ``q`` and whether each foot is down."""
        _, down = self._contacts(q, balance)
        return [self.data.oMf[f].copy() for f in self.foot], down

    def swing_targets(self, q: np.ndarray, feet: list, foot: int, xy: np.ndarray, z: float, yaw: float) -> np.ndarray:
        """Leg joint targets with foot ``foot`` (0 left, 1 right) at (xy, z) and flat at ``yaw``,
        the other where it is in ``feet`` (:meth:`feet` of ``q``), from the base pose of ``q``."""
        targets = list(feet)
        targets[foot] = self.pin.SE3(_rz(yaw), np.array([xy[0], xy[1], z]))
        return self._ik(q, targets)

    def _ik(self, q: np.ndarray, feet: list) -> np.ndarray:
        """Leg joints (10,) putting each foot frame at ``feet[i]`` from the base pose of ``q``
        (Pinocchio), a few Gauss-Newton steps from its joints, clipped to the joint limits."""
        pin, model, data = self.pin, self.model, self.data
        qi = q.copy()
        rows = [0, 1, 2, 4, 5]                    # local frame: all but the roll about the foot's x
        for _ in range(self.iterations):
            pin.computeJointJacobians(model, data, qi)
            pin.updateFramePlacements(model, data)
            for i in (0, 1):
                err = pin.log6(data.oMf[self.foot[i]].inverse() * feet[i]).vector
                J = pin.getFrameJacobian(model, data, self.foot[i], pin.ReferenceFrame.LOCAL)
                Jl = J[rows][:, self.cols[i]]
                dq = np.linalg.solve(Jl.T @ Jl + 1e-6 * np.eye(5), Jl.T @ err[rows])
                qi[7 + self.cols[i] - 6] += dq
        return np.clip(qi[7:][_LEGS], POSITION_LOWER[_LEGS], POSITION_UPPER[_LEGS])

    def targets(self, state: State, balance) -> np.ndarray:
        pin, model, data = self.pin, self.model, self.data
        q, _ = balance.measured(state)
        pts, down = self._contacts(q, balance)
        feet = []
        for i in (0, 1):
            M = data.oMf[self.foot[i]]
            yaw = float(np.arctan2(M.rotation[1, 0], M.rotation[0, 0]))
            feet.append(pin.SE3(_rz(yaw), np.array([M.translation[0], M.translation[1], self.z_foot])))
        if down[0] != down[1]:                      # one foot in the air: beside the other
            g = 0 if down[0] else 1
            a = 1 - g
            M = feet[g] * self.rel[a]
            yaw = float(np.arctan2(M.rotation[1, 0], M.rotation[0, 0]))
            feet[a] = pin.SE3(_rz(yaw), np.array([M.translation[0], M.translation[1], self.z_foot]))
        # the reference base pose over the target feet, as the static balance defines it
        c_pts = np.array([feet[i].act(data.oMf[self.foot[i]].actInv(pts[c]))
                          for i in (0, 1) for c in (2 * i, 2 * i + 1)])
        R_feet = _rz(balance._feet_yaw(c_pts))
        p_ref = c_pts.mean(axis=0) + R_feet @ balance.base_offset
        R_ref = R_feet @ balance.base_rotation
        qi = q.copy()
        qi[:3] = p_ref
        qi[3:7] = pin.Quaternion(R_ref).coeffs()
        return self._ik(qi, feet)


def _rz(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def make_hold(cfg: StackConfig) -> StanceHold | None:
    """The stance hold of ``cfg`` (None with ``interpolator.hold: false``: damping when plans stop)."""
    return StanceHold(cfg) if cfg.interpolator.hold else None


def blend(w: float, plan_side: tuple[np.ndarray, np.ndarray, np.ndarray] | None,
          hold: HoldTarget) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(q, qd, tau) = (1 - w) plan + w hold (the hold's joint rate is 0)."""
    zero = np.zeros(NJ)
    if plan_side is None or w >= 1.0:
        return hold.q.copy(), zero, hold.tau.copy()
    q, qd, tau = plan_side
    return (1 - w) * q + w * hold.q, (1 - w) * qd, (1 - w) * tau + w * hold.tau
