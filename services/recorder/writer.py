"""Logging core of the recorder: decoded wbmpc messages -> a Rerun recording (no Zenoh here).

Time axis: every row is logged on the ``sim_time`` timeline (a duration, exact to the
nanosecond): the simulated time of the *run*, the message's ``t_ns`` plus the start of its episode
(``wbmpc reset`` restarts the stack's clock at 0; episode k starts where episode k-1 ended, see
``derived.EpisodeClock``; a run without resets has ``sim_time == t_ns``); velocity commands and
pushes use ``t_apply_ns`` when it is set and otherwise the latest simulated time seen
(``t_apply_ns == 0`` means "on receipt"). The views' layout and the rows derived for them
(held commands, contact schedule, joints per limb, rates, ...) are in ``blueprint.py`` and
``views.py``.

Entity tree (``/robot/<body>`` poses are world poses, so every body sits directly under
``/robot``)::

    /robot/<body>/<geom_index>        static Capsules3D | Boxes3D | Ellipsoids3D in the body frame
    /robot/<body>                     Transform3D per body (every pose_every-th logged state)
    /robot/torso/trajectory           LineStrips3D of the recent base positions (world frame)
    /robot/left_foot/trajectory       ... of the left foot, /robot/right_foot/trajectory
    /state/{base_height,base_vx,base_vy,base_wz,fell}    Scalars (every logged state; vx, vy in the
                                      heading frame, like the command)
    /plan/torso                       LineStrips3D of the planned base positions over the knots
    /plan/feet                        Points3D of the planned contact points at every knot
    /plan/forces                      Arrows3D of the knot-0 contact forces at the knot-0 contacts
    /plan/timing, /plan/margins, /plan/residuals   Scalars, one series per name (SeriesLines names)
    /setpoint/q_des, /setpoint/tau_ff Scalars, one series per joint; /setpoint/fallback Scalars
    /cmd/velocity/{vx,vy,wz,height}   Scalars
    /cmd/push                         Arrows3D at the pushed body's centre of mass, /cmd/push/log TextLog
    /control                          TextLog of start/stop
    /diag/<service>                   Scalars, one series per numeric (or boolean) diag value
    /diag/<service>/alive             Scalars 1 / 0 when the service's liveliness token appears /
                                      disappears, and /diag/alive/<service> TextLog of the same

What is logged is set by the recording level (:class:`shared.config.RecordLevel`): one state,
setpoint, plan and diag (per service) in N. The node decimates on the raw bytes before decoding
and calls :meth:`RecordingWriter.log`; in-process callers hand every message to
:meth:`RecordingWriter.write`, which applies the same counters.

Memory and file size go with the number of chunks (the file sink keeps ~2 KB of footer manifest
per chunk until the file is closed; every chunk has its own schema on disk), so scalars and body
transforms are buffered and sent with ``send_columns`` (one chunk per entity per
:meth:`RecordingWriter.flush`), grouped values share one entity, and the Rerun batcher of the row
by row logs (plan and trajectory geometry, text) ticks at the level's flush period.
"""
from __future__ import annotations

import collections
import datetime
import logging
import uuid
from pathlib import Path

import mujoco
import numpy as np
import rerun as rr

from shared.config import RecordLevel, RecorderConfig
from shared.errors import ConfigError, WbmpcError
from shared.messages import Control, Diag, Message, Plan, Push, Setpoint, State, VelocityCommand
from shared.topics import Topics
from shared.robot import MODEL_PATH
from shared.robot.conventions import heading_velocity, planner_to_mujoco
from shared.robot.layout import CONTACTS, FEET, JOINT_NAMES

from services.recorder import blueprint
from services.recorder.policy import Decimator, level_of
from services.recorder.views import ViewRows

log = logging.getLogger(__name__)

TIMELINE = "sim_time"
TRAJECTORY_WINDOW_S = 10.0     #: length of the trajectory strips [s of sim time]
TRAJECTORY_SAMPLE_S = 0.02     #: spacing of the trajectory points [s of sim time]
FORCE_SCALE = 0.002            #: plan contact force arrows [m/N]
PUSH_SCALE = 0.005             #: push arrows [m/N]
MAX_BUFFERED_ROWS = 5000       #: a buffered entity is sent once it holds this many rows
BATCHER_BYTES = 8 << 20        #: the Rerun batcher also sends a chunk once it holds this many bytes

_CONTACT_COLORS = np.array(blueprint.contact_colors(), np.uint8)
_TRAJ_COLORS = {"torso": blueprint.TORSO_ACTUAL, **blueprint.FOOT_COLORS}


def _ns(t_ns: int) -> np.timedelta64:
    return np.timedelta64(int(t_ns), "ns")


def _part(name: str) -> str:
    return rr.escape_entity_path_part(str(name))


def open_recording(*, rrd: str | Path | None = None, connect: str | None = None,
                   application_id: str = "wbmpc", recording_id: str | None = None,
                   flush_s: float = 0.2) -> rr.RecordingStream:
    """A new recording stream writing to the file ``rrd`` or streaming to a viewer at ``connect``.

    Exactly one of them must be given. ``connect`` is a gRPC URL such as
    ``rerun+http://127.0.0.1:9876/proxy``. ``flush_s`` is the tick of Rerun's batcher of the
    row-by-row logs (fewer, larger chunks when longer).
    """
    if (rrd is None) == (connect is None):
        raise WbmpcError("open_recording: give exactly one of rrd and connect")
    batcher = rr.ChunkBatcherConfig(flush_tick=datetime.timedelta(seconds=float(flush_s)),
                                    flush_num_bytes=BATCHER_BYTES)
    rec = rr.RecordingStream(application_id, recording_id=recording_id or uuid.uuid4().hex,
                             batcher_config=batcher)
    if rrd is not None:
        Path(rrd).parent.mkdir(parents=True, exist_ok=True)
        rec.save(str(rrd))
    else:
        rec.connect_grpc(connect)
    rec.send_blueprint(blueprint.default_blueprint())
    return rec


def release_closed_streams() -> None:
    """Free the recording streams nothing refers to any more (a closed segment's, the blueprint
    streams ``send_blueprint`` makes).

    Rerun's Python bindings keep every stream they create in a process-wide list, and one whose
    last Python reference goes only moves to a list of orphans: each is freed (its batcher,
    sink threads and buffers) only by ``flush_and_cleanup_orphaned_recordings``, which ``rr.init``
    calls and this recorder (no global recording) otherwise never would. Without it every segment
    rotation kept ~2 MB for the life of the process (a replay with 30 s segments: +236 MB per hour
    of stack time). It flushes the open streams first (blocking): call it from the writer.
    """
    rr.bindings.flush_and_cleanup_orphaned_recordings()


class _ColumnBuffer:
    """Rows of one entity waiting for ``send_columns``: times [ns] and values."""

    __slots__ = ("t", "rows")

    def __init__(self):
        self.t: list[int] = []
        self.rows: list = []


class _SeriesGroup:
    """Named values logged as one Scalars entity with one series per name (``SeriesLines``).

    A name not seen before is appended: the rows buffered so far are sent first (a chunk's rows
    all have the same width) and the series names are logged again."""

    __slots__ = ("path", "names", "index", "buf", "named")

    def __init__(self, path: str, names=()):
        self.path = path
        self.names: list[str] = []
        self.index: dict[str, int] = {}
        self.buf = _ColumnBuffer()
        self.named = False
        for n in names:
            self.index[n] = len(self.names)
            self.names.append(n)


class RecordingWriter:
    """Logs wbmpc messages into ``rec``; single-threaded (call it from one thread only).

    ``write(msg)`` applies the level's decimation and logs what it keeps; ``log(msg)`` logs a
    message that was kept already (the node decimates on the raw bytes); ``flush()`` sends the
    buffered columns (call it periodically); ``attach(rec)`` moves on to a new recording stream
    (the next segment: the static data is logged again); ``close()`` flushes everything and closes
    the sinks, after which an ``.rrd`` file is complete (it has its footer).
    """

    def __init__(self, rec: rr.RecordingStream, cfg: RecorderConfig, *, level: RecordLevel | None = None,
                 model_path: str | Path = MODEL_PATH, max_buffered_rows: int = MAX_BUFFERED_ROWS,
                 topics: Topics = Topics(), state_every_ticks: int = 1):
        level = level or level_of(cfg)
        if level is None:
            raise ConfigError("recorder.level is off: there is nothing to write")
        self.rec = rec
        self.level = level
        self.decimator = Decimator(level, topics, state_every_ticks)
        self._keys = {"state": topics.state, "setpoint": topics.setpoint, "plan": topics.plan,
                      "cmd_velocity": topics.cmd_velocity, "cmd_push": topics.cmd_push,
                      "control": topics.control}
        self._topics = topics
        # poses every state_every * pose_every plant ticks, whatever the states' cadence
        logged = self.decimator.every("state") * max(1, state_every_ticks)
        self.pose_every = max(1, round(level.state_every * level.pose_every / logged))
        self.trajectory_log_s = float(level.trajectory_log_s)
        self.max_buffered_rows = max(1, int(max_buffered_rows))
        self.model = mujoco.MjModel.from_xml_path(str(model_path))
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.body_ids = list(range(1, m.nbody))
        self.body_names = [m.body(i).name for i in self.body_ids]
        self._body_paths = [f"/robot/{_part(n)}" for n in self.body_names]
        self._body_index = {n: i for i, n in zip(self.body_ids, self.body_names)}
        self._contact_sites = np.array([m.site(c).id for c in CONTACTS])
        self._traj_bodies = {"torso": m.body("base").id,
                             **{f: m.body(f).id for f in FEET}}
        self._traj: dict[str, collections.deque] = {k: collections.deque() for k in self._traj_bodies}
        self._traj_t: collections.deque = collections.deque()
        self._traj_next_sample = None
        self._traj_next_log = None
        self._paths: dict[tuple[str, str], str] = {}
        self._feet_colors: dict[int, np.ndarray] = {}
        self._scalars: dict[str, _ColumnBuffer] = {}
        self._groups: dict[str, _SeriesGroup] = {}
        for g in ("/setpoint/q_des", "/setpoint/tau_ff"):
            self._groups[g] = _SeriesGroup(g, JOINT_NAMES)
        self._poses: dict[int, _ColumnBuffer] = {}
        self._n_state = 0
        self._last_qpos: np.ndarray | None = None
        self._last_kin_t: int | None = None
        self._last_state_t: int | None = None
        self._pending_state: State | None = None
        self._closed = False
        self.views = ViewRows(self)
        self._handlers = {State: self._state, Setpoint: self._setpoint, Plan: self._plan,
                          VelocityCommand: self._velocity, Push: self._push, Diag: self._diag,
                          Control: self._control}
        #: messages logged, per kind, and in total
        self.logged_by_kind: collections.Counter = collections.Counter()
        self.logged = 0
        #: simulated time of the newest state [ns] (its episode's clock, not the run time; 0 before the first)
        self.latest_t_ns = 0
        self._log_model()

    def attach(self, rec: rr.RecordingStream) -> rr.RecordingStream:
        """Send everything buffered to the current stream, then log into ``rec`` from now on
        (the static model, styles and series names are logged into it first); returns the old
        stream (still open: the caller closes it)."""
        self.flush()
        old, self.rec = self.rec, rec
        self._log_model()
        for g in self._groups.values():
            g.named = False
        return old

    # ------------------------------------------------------------------ model
    def _log_model(self) -> None:
        m = self.model
        g = mujoco.mjtGeom
        for gid in range(m.ngeom):
            bid = int(m.geom_bodyid[gid])
            if bid == 0:                      # the floor and anything else of the world body
                continue
            path = f"/robot/{_part(m.body(bid).name)}/{gid}"
            typ, size = int(m.geom_type[gid]), m.geom_size[gid]
            pos, quat = m.geom_pos[gid], m.geom_quat[gid]
            xyzw = [quat[1], quat[2], quat[3], quat[0]]
            color = (np.clip(m.geom_rgba[gid], 0, 1) * 255).astype(np.uint8)
            if typ == g.mjGEOM_CAPSULE:
                # MuJoCo: centred, along local z, half-length size[1]; Rerun: starts at its origin.
                R = np.empty(9)
                mujoco.mju_quat2Mat(R, quat)
                start = pos - R.reshape(3, 3)[:, 2] * size[1]
                arch = rr.Capsules3D(lengths=[2 * size[1]], radii=[size[0]], translations=[start],
                                     quaternions=[xyzw], colors=[color], fill_mode="solid")
            elif typ == g.mjGEOM_BOX:
                arch = rr.Boxes3D(half_sizes=[size], centers=[pos], quaternions=[xyzw],
                                  colors=[color], fill_mode="solid")
            elif typ == g.mjGEOM_SPHERE:
                arch = rr.Ellipsoids3D(half_sizes=[[size[0]] * 3], centers=[pos], colors=[color],
                                       fill_mode="solid")
            else:
                log.debug("geom %d of type %d not drawn", gid, typ)
                continue
            self.rec.log(path, arch, static=True)
        rec = self.rec
        for name in self._traj_bodies:
            # The strips hold world positions: pin them to the (untransformed) /robot frame,
            # else /robot/left_foot/trajectory would inherit the foot's pose.
            rec.log(f"/robot/{name}/trajectory", rr.CoordinateFrame("tf#/robot"),
                    rr.LineStrips3D.from_fields(radii=[0.004], colors=[_TRAJ_COLORS[name]]),
                    static=True)
        # Styles are static; the per-message rows carry geometry only (cheaper to log and store).
        rec.log("/plan/torso", rr.LineStrips3D.from_fields(radii=[0.005], colors=[blueprint.TORSO_PLAN]),
                static=True)
        rec.log("/plan/feet", rr.Points3D.from_fields(radii=[0.006]), static=True)
        rec.log("/plan/forces", rr.Arrows3D.from_fields(colors=_CONTACT_COLORS), static=True)   # no labels
        rec.log("/cmd/push", rr.Arrows3D.from_fields(colors=[blueprint.PUSH]), static=True)
        blueprint.log_styles(rec)

    # ------------------------------------------------------------------ buffering
    def _path(self, group: str, name: str) -> str:
        key = (group, name)
        p = self._paths.get(key)
        if p is None:
            p = self._paths[key] = f"{group}/{_part(name)}"
        return p

    def _scalar(self, path: str, t_ns: int, value: float) -> None:
        buf = self._scalars.get(path)
        if buf is None:
            buf = self._scalars[path] = _ColumnBuffer()
        buf.t.append(t_ns)
        buf.rows.append(value)
        if len(buf.t) >= self.max_buffered_rows:
            self._send_scalars(path, buf)

    def _series(self, path: str, t_ns: int, values: dict | list) -> None:
        """One row of the series group ``path``: a {name: value} dict, or a list in the group's
        name order."""
        g = self._groups.get(path)
        if g is None:
            g = self._groups[path] = _SeriesGroup(path)
        if isinstance(values, dict):
            new = [n for n in values if n not in g.index]
            if new:
                self._send_group(g)
                for n in new:
                    g.index[n] = len(g.names)
                    g.names.append(n)
                g.named = False
            row = [np.nan] * len(g.names)
            for n, x in values.items():
                row[g.index[n]] = x
        else:
            row = values
        g.buf.t.append(t_ns)
        g.buf.rows.append(row)
        if len(g.buf.t) >= self.max_buffered_rows:
            self._send_group(g)

    def _send_group(self, g: _SeriesGroup) -> None:
        if not g.named and g.names:
            self.rec.log(g.path, rr.SeriesLines(names=g.names), static=True)
            g.named = True
        buf = g.buf
        if not buf.t:
            return
        self.rec.send_columns(
            g.path, indexes=[rr.TimeColumn(TIMELINE, duration=np.array(buf.t, dtype="timedelta64[ns]"))],
            columns=rr.Scalars.columns(scalars=np.asarray(buf.rows, dtype=np.float64)))
        buf.t.clear()
        buf.rows.clear()

    def _send_scalars(self, path: str, buf: _ColumnBuffer) -> None:
        if not buf.t:
            return
        self.rec.send_columns(
            path, indexes=[rr.TimeColumn(TIMELINE, duration=np.array(buf.t, dtype="timedelta64[ns]"))],
            columns=rr.Scalars.columns(scalars=np.asarray(buf.rows, dtype=np.float64)))
        buf.t.clear()
        buf.rows.clear()

    def _send_poses(self, k: int, buf: _ColumnBuffer) -> None:
        if not buf.t:
            return
        rows = np.asarray(buf.rows)           # (n, 7): x y z qx qy qz qw
        self.rec.send_columns(
            self._body_paths[k],
            indexes=[rr.TimeColumn(TIMELINE, duration=np.array(buf.t, dtype="timedelta64[ns]"))],
            columns=rr.Transform3D.columns(translation=rows[:, :3], quaternion=rows[:, 3:]))
        buf.t.clear()
        buf.rows.clear()

    def flush(self, *, blocking: bool = False, timeout_s: float = 10.0) -> None:
        """Send every buffered column; then start (or, if ``blocking``, wait for) a sink flush."""
        for path, buf in self._scalars.items():
            self._send_scalars(path, buf)
        for g in self._groups.values():
            self._send_group(g)
        for k, buf in self._poses.items():
            self._send_poses(k, buf)
        self.rec.flush(timeout_sec=timeout_s if blocking else 0.0)

    # ------------------------------------------------------------------ kinematics
    def _kinematics(self, qpos: np.ndarray) -> mujoco.MjData:
        d = self.data
        d.qpos[:] = qpos
        mujoco.mj_kinematics(self.model, d)
        return d

    def _log_bodies(self, t_ns: int, qpos: np.ndarray) -> None:
        d = self._kinematics(qpos)
        xpos, xquat = d.xpos, d.xquat
        for k, bid in enumerate(self.body_ids):
            buf = self._poses.get(k)
            if buf is None:
                buf = self._poses[k] = _ColumnBuffer()
            q = xquat[bid]
            buf.t.append(t_ns)
            buf.rows.append((xpos[bid, 0], xpos[bid, 1], xpos[bid, 2], q[1], q[2], q[3], q[0]))
            if len(buf.t) >= self.max_buffered_rows:
                self._send_poses(k, buf)
        self._last_kin_t = t_ns
        self._trajectory(t_ns, d)

    def _trajectory(self, t_ns: int, d: mujoco.MjData) -> None:
        t = t_ns * 1e-9
        if self._traj_t and t < self._traj_t[-1]:      # time went back (a new run): start over
            self._clear_trajectory()
        if self._traj_next_sample is None or t >= self._traj_next_sample:
            self._traj_next_sample = t + TRAJECTORY_SAMPLE_S
            self._traj_t.append(t)
            for name, bid in self._traj_bodies.items():
                self._traj[name].append(d.xpos[bid].copy())
            while self._traj_t and self._traj_t[0] < t - TRAJECTORY_WINDOW_S:
                self._traj_t.popleft()
                for dq in self._traj.values():
                    dq.popleft()
        if self._traj_next_log is None or t >= self._traj_next_log:
            self._traj_next_log = t + self.trajectory_log_s
            self._log_trajectory(t_ns)

    def _clear_trajectory(self) -> None:
        self._traj_t.clear()
        for dq in self._traj.values():
            dq.clear()
        self._traj_next_sample = self._traj_next_log = None

    def _log_trajectory(self, t_ns: int) -> None:
        self.rec.set_time(TIMELINE, duration=_ns(t_ns))
        for name, dq in self._traj.items():
            if len(dq) >= 2:
                self.rec.log(f"/robot/{name}/trajectory", rr.LineStrips3D.from_fields(strips=[np.array(dq)]))

    # ------------------------------------------------------------------ messages
    def key_of(self, msg: Message) -> str:
        """The Zenoh key ``msg`` travels on (the decimation counts per key)."""
        if isinstance(msg, Diag):
            return self._topics.diag(msg.service)
        return self._keys.get(msg.KIND, msg.KIND)

    def write(self, msg: Message) -> bool:
        """Log ``msg`` if the level's decimation keeps it (True if it was logged)."""
        if self.decimator.keep(self.key_of(msg)) is None:
            if isinstance(msg, State):
                self._pending_state = msg        # logged at close() if no later one is
            return False
        self.log(msg)
        return True

    def log(self, msg: Message) -> None:
        """Log one decoded message (unknown types are ignored)."""
        if self._closed:
            raise WbmpcError("the recording writer is closed")
        handler = self._handlers.get(type(msg))
        if handler is None:
            return
        handler(msg)
        self.logged += 1
        self.logged_by_kind[msg.KIND] += 1

    def _control(self, msg: Control) -> None:
        self.rec.set_time(TIMELINE, duration=_ns(self.views.clock.other(msg.t_ns)))
        self.rec.log("/control", rr.TextLog(
            f"control {msg.action} duration_s={msg.duration_s:g} (seq {msg.seq})", level="INFO"))

    def _state(self, s: State) -> None:
        q, v = s.q, s.v
        t, new_episode = self.views.state(s)          # run time; a new episode starts a new trail
        if new_episode:
            self._clear_trajectory()
        self._pending_state = None
        self._scalar("/state/base_height", t, float(q[2]))
        vx, vy, wz = heading_velocity(q, v)           # heading frame, as the command
        self._scalar("/state/base_vx", t, vx)
        self._scalar("/state/base_vy", t, vy)
        self._scalar("/state/base_wz", t, wz)
        self._scalar("/state/fell", t, 1.0 if s.fell else 0.0)
        self._last_qpos = q
        self._last_state_t = t
        self.latest_t_ns = s.t_ns          # the stack's clock (of this episode), as in every diag
        if self._n_state % self.pose_every == 0:
            self._log_bodies(t, q)
            self.views.posed(t, s)
            self.views.collision(t, self.data)      # the kinematics of the pose just logged
        self._n_state += 1

    def _setpoint(self, sp: Setpoint) -> None:
        t = self.views.clock.other(sp.t_ns)
        self.views.setpoint(t, sp)
        self._series("/setpoint/q_des", t, sp.q_des.tolist())
        self._series("/setpoint/tau_ff", t, sp.tau_ff.tolist())
        self._scalar("/setpoint/fallback", t, 1.0 if sp.fallback else 0.0)

    def _plan(self, p: Plan) -> None:
        t = self.views.clock.other(p.t_ns)
        self.views.plan(t, p)
        k = p.knots_s.shape[0]
        feet = np.empty((k, len(CONTACTS), 3))
        for i in range(k):
            qpos, _ = planner_to_mujoco(p.q[i], p.v[i])
            feet[i] = self._kinematics(qpos).site_xpos[self._contact_sites]
        rec = self.rec
        rec.set_time(TIMELINE, duration=_ns(t))
        colors = self._feet_colors.get(k)
        if colors is None:
            colors = self._feet_colors[k] = np.tile(_CONTACT_COLORS, (k, 1))
        rec.log("/plan/torso", rr.LineStrips3D.from_fields(strips=[p.q[:, :3]]))
        rec.log("/plan/feet", rr.Points3D.from_fields(positions=feet.reshape(-1, 3), colors=colors))
        rec.log("/plan/forces", rr.Arrows3D.from_fields(origins=feet[0],
                                                        vectors=p.forces[0] * FORCE_SCALE))
        for group, values in (("/plan/timing", p.timing_ms), ("/plan/margins", p.margins),
                              ("/plan/residuals", p.residuals)):
            if values:
                self._series(group, t, values)

    def _command_time(self, msg: VelocityCommand | Push) -> int:
        """Simulated time of a command: when it applies, else the latest state's time (the
        message's own t_ns is the sender's wall clock, not simulated time)."""
        return self.views.clock.other(msg.t_apply_ns) if msg.t_apply_ns else (self._last_state_t or 0)

    def _velocity(self, c: VelocityCommand) -> None:
        t = self._command_time(c)
        self._scalar("/cmd/velocity/vx", t, c.vx)
        self._scalar("/cmd/velocity/vy", t, c.vy)
        self._scalar("/cmd/velocity/wz", t, c.wz)
        self._scalar("/cmd/velocity/height", t, c.height)
        self.views.velocity(t, c)

    def _push(self, p: Push) -> None:
        t = self._command_time(p)
        bid = self._body_index.get(p.body)
        origin = np.zeros(3)
        if bid is not None and self._last_qpos is not None:
            origin = self._kinematics(self._last_qpos).xipos[bid].copy()
        rec = self.rec
        rec.set_time(TIMELINE, duration=_ns(t))
        rec.log("/cmd/push", rr.Arrows3D.from_fields(origins=[origin], vectors=[p.force * PUSH_SCALE],
                                                     labels=[p.body]))
        f, tq = p.force, p.torque
        known = "" if bid is not None else " (unknown body)"
        rec.log("/cmd/push/log", rr.TextLog(
            f"push {p.body}{known}: force [{f[0]:.1f} {f[1]:.1f} {f[2]:.1f}] N, torque "
            f"[{tq[0]:.1f} {tq[1]:.1f} {tq[2]:.1f}] N m for {p.duration_s:g} s", level="INFO"))
        # the arrow disappears when the push ends
        rec.set_time(TIMELINE, duration=_ns(t + int(round(p.duration_s * 1e9))))
        rec.log("/cmd/push", rr.Clear(recursive=False))

    def mark_alive(self, service: str, alive: bool) -> None:
        """Mark a service appearing (``alive``) or disappearing, at the latest state's time."""
        if self._closed:
            return
        t = self._last_state_t or 0
        self._scalar(self._path(self._path("/diag", service), "alive"), t, 1.0 if alive else 0.0)
        self.rec.set_time(TIMELINE, duration=_ns(t))
        self.rec.log(f"/diag/alive/{_part(service)}", rr.TextLog(
            f"{service} {'alive' if alive else 'gone (liveliness token lost)'}",
            level="INFO" if alive else "WARN"))

    def _diag(self, d: Diag) -> None:
        t = self.views.clock.other(d.t_ns)
        values = {k: float(x) for k, x in d.values.items() if not isinstance(x, str)}
        if values:
            self._series(self._path("/diag", d.service), t, values)
        self.views.diag(t, d)

    # ------------------------------------------------------------------ end
    def close(self, *, timeout_s: float = 30.0) -> bool:
        """Log the final pose, send everything, wait for the sinks and close them.

        Returns False if the sink could not take everything (e.g. no viewer at the ``connect``
        URL); the error is logged, the sinks are closed anyway.
        """
        if self._closed:
            return True
        ok = True
        if self._pending_state is not None:          # the newest state, skipped by the decimation
            self.log(self._pending_state)
        if self._last_qpos is not None and self._last_kin_t != self._last_state_t:
            self._log_bodies(self._last_state_t, self._last_qpos)
        if self._last_state_t is not None:
            self._log_trajectory(self._last_state_t)     # the whole trail, up to the end
        self.views.close(self._last_state_t)
        try:
            self.flush(blocking=True, timeout_s=timeout_s)
        except RuntimeError as e:         # rerun raises RuntimeError when a flush fails or times out
            log.error("recording not fully flushed: %s", e)
            ok = False
        self._closed = True
        self.rec.disconnect()     # closes the file sink and writes its footer
        return ok
