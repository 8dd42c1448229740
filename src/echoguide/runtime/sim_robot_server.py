"""A simulated position-controlled robot behind OpenIGTLink, in a child process: the robot bridge's test peer.

The child runs what a robot's own controller runs: a 1 kHz loop on the host
clock that integrates a :class:`~echoguide.sim.robot.SimulatedPhantom`
(plant time = the host clock since the child started), applies each wrist
set point that arrives as a ``TRANSFORM`` named ``TargetPose`` through a PD
controller (:class:`~echoguide.robot.control.PDController`, the thesis'
gains, its feed-forward velocity zero), and reports the encoder reading as
a ``TRANSFORM`` named ``CurrentPose`` every step (robot base frame, mm; see
:mod:`echoguide.stream.robot_bridge`).

The watchdog. A force is commanded to the plant only when a new set point
has arrived; the plant's command watchdog
(:attr:`SimulatedPhantom.command_timeout_s`, default 25 ms) brakes the
wrist to rest once that long has passed in plant time since the last one
was applied, whether the link dropped or the sender stalled. Between set
points (1 kHz from the loop) the force is held.

:class:`SimulatedRobotServer` starts the child, tells its port, and answers
:meth:`SimulatedRobotServer.log` (the plant's state, its watchdog trips and
when the newest brake took over, in plant time); ``mute(True)`` stops the
pose reports (a robot whose link stalls) while the plant goes on.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from echoguide.runtime import _child_process as child

__all__ = ["SimulatedRobotServer", "SimulatedRobotServerError"]


class SimulatedRobotServerError(RuntimeError):
    """The simulated robot server failed, died or stopped answering."""


class SimulatedRobotServer:
    """A :class:`~echoguide.sim.robot.SimulatedPhantom` with a PD controller behind an OpenIGTLink server.

    Parameters
    ----------
    wrist0_mm : (3,) initial wrist position (robot frame, mm).
    port : int
        0: a free port (see :attr:`port`). The server binds 127.0.0.1.
    command_timeout_s : float
        The robot's watchdog: it brakes once no set point was applied for this long (plant time).
    control_hz : float
        The robot controller's rate.
    """

    def __init__(self, wrist0_mm=(0.0, 0.0, 0.0), *, port: int = 0, command_timeout_s: float = 0.025,
                 control_hz: float = 1000.0, reply_timeout_s: float = 10.0) -> None:
        if not (command_timeout_s > 0 and control_hz > 0):
            raise ValueError("command_timeout_s and control_hz must be positive")
        self.settings = {"wrist0_mm": [float(v) for v in np.asarray(wrist0_mm, dtype=float).reshape(3)],
                         "port": int(port), "command_timeout_s": float(command_timeout_s),
                         "control_hz": float(control_hz)}
        self.reply_timeout_s = float(reply_timeout_s)
        self.port: int | None = None
        self._child = None
        self._lock = threading.Lock()

    def start(self) -> "SimulatedRobotServer":
        self._child = child.spawn(_serve, (self.settings,), "echoguide-sim-robot")
        try:
            kind, port = child.receive(*self._child, 60.0, "start", SimulatedRobotServerError)
        except BaseException:
            self.close()
            raise
        if kind != "ready":
            raise SimulatedRobotServerError(f"robot server sent {kind!r} instead of 'ready'")
        self.port = int(port)
        return self

    def _ask(self, msg) -> tuple:
        if self._child is None:
            raise RuntimeError("SimulatedRobotServer is not running; call start()")
        with self._lock:
            child.send(self._child[1], msg, SimulatedRobotServerError)
            return child.receive(*self._child, self.reply_timeout_s, msg[0], SimulatedRobotServerError)

    def log(self) -> dict:
        """The robot's state: ``t_s`` (plant time), ``wrist_mm`` and ``velocity_mm_s`` (true),
        ``set_points`` (applied), ``last_set_point_s`` (plant time the newest was applied),
        ``watchdog_trips``, ``brake_started_s`` (plant time the newest brake took over, or None),
        ``braking`` (braking now)."""
        return self._ask(("log",))[1]

    def mute(self, muted: bool = True) -> None:
        """Stop (True) or resume the pose reports; the plant and its controller go on."""
        self._ask(("mute", bool(muted)))

    def close(self, timeout_s: float = 5.0) -> None:
        if self._child is not None:
            child.stop([self._child], timeout_s)
            self._child = None

    def __enter__(self) -> "SimulatedRobotServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()


def _serve(conn, settings: dict, parent_pid: int) -> None:
    """The child (see the module docstring)."""
    from echoguide.robot.control import PDController, TargetCommand
    from echoguide.sim.robot import SimulatedPhantom
    from echoguide.stream.codec import TransformMessage
    from echoguide.stream.robot_bridge import CURRENT_POSE_DEVICE, TARGET_POSE_DEVICE
    from echoguide.stream.transport import IgtlServer

    plant = SimulatedPhantom(wrist_mm=settings["wrist0_mm"], command_timeout_s=settings["command_timeout_s"])
    controller = PDController(max_target_age_s=3600.0)  # staleness is the plant watchdog's
    lock = threading.Lock()
    pending: list = []  # the newest set point not yet applied
    stop = threading.Event()
    flags = {"muted": False, "set_points": 0, "last_set_point_s": None}
    t0 = time.perf_counter()
    box: dict = {}

    def on_message(_conn, msg):
        if isinstance(msg, TransformMessage) and msg.device_name == TARGET_POSE_DEVICE:
            w = np.asarray(msg.matrix[:3, 3], dtype=float)
            if np.all(np.isfinite(w)):
                with lock:
                    pending[:] = [w]

    def loop():
        dt = 1.0 / settings["control_hz"]
        next_t = 0.0
        while not stop.is_set():
            next_t += dt
            wait = next_t - (time.perf_counter() - t0)
            if wait > 0:
                time.sleep(wait)
            elif wait < -0.05:
                next_t = time.perf_counter() - t0
            with lock:
                t = time.perf_counter() - t0
                if t > plant._t_s:
                    plant.advance(t - plant._t_s)
                state = plant.read()
                if pending:
                    goal = pending.pop()
                    out = controller.force(plant._t_s, state.wrist_mm, state.velocity_mm_s,
                                           TargetCommand(goal, plant._t_s))
                    plant.command_force(out.force_N)
                    flags["set_points"] += 1
                    flags["last_set_point_s"] = plant._t_s
                muted = flags["muted"]
            if not muted:
                m = np.eye(4)
                m[:3, 3] = state.wrist_mm
                box["server"].broadcast(TransformMessage(device_name=CURRENT_POSE_DEVICE, matrix=m))

    def start():
        box["server"] = IgtlServer("127.0.0.1", settings["port"], on_message=on_message)
        box["thread"] = threading.Thread(target=loop, name="echoguide-sim-robot", daemon=True)
        box["thread"].start()
        return ("ready", box["server"].port)

    def handle(msg, shm):
        if msg[0] == "log":
            with lock:
                snap = {"t_s": plant._t_s, "wrist_mm": plant.true_wrist_mm.tolist(),
                        "velocity_mm_s": plant._v_mm_s.tolist(), "set_points": flags["set_points"],
                        "last_set_point_s": flags["last_set_point_s"], "watchdog_trips": plant.watchdog_trips,
                        "brake_started_s": plant.brake_started_s, "braking": plant._tripped or plant._braking}
            conn.send(("log", snap))
        elif msg[0] == "mute":
            with lock:
                flags["muted"] = bool(msg[1])
            conn.send(("ok",))
        else:
            conn.send(("error", f"unknown request {msg[0]!r}"))

    try:
        child.serve(conn, parent_pid, start, handle)
    finally:
        stop.set()
        if "thread" in box:
            box["thread"].join(2.0)
        if "server" in box:
            box["server"].close()
