"""A simulated position-controlled robot behind OpenIGTLink, in a child process; optionally the scanner imaging it.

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

With a ``rig_factory`` the child is a whole simulated operating room seen
from outside: it builds the rig (:mod:`echoguide.sim.rigs`), starts the wrist
at the rig's resting position, and a scanner thread renders the rig's scene
at ``rate_hz`` on the plant's clock, with the instrument where the plant's
wrist truly is, and sends each volume as an IMAGE to whoever connects to
``scanner_port`` (the us frame as RAS, :func:`~echoguide.stream.codec.volume_to_image`).
The log then adds the true tip error (the tip through the rig's port
against the true target plus the offset, robot frame).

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
    rig_factory : callable, optional
        Picklable, returns a :class:`~echoguide.sim.rigs.ServoRig`: the child
        also images the rig (see the module docstring); ``wrist0_mm`` is then
        the rig's.
    scanner_port : int
        The scanner's OpenIGTLink port (0: a free one, see :attr:`scanner_port`).
    rate_hz : float
        The scanner's volume rate.
    wrist_start_offset_mm : (3,) array_like
        With a rig: start the wrist this far from the rig's resting position (robot frame, mm).
    """

    def __init__(self, wrist0_mm=(0.0, 0.0, 0.0), *, port: int = 0, command_timeout_s: float = 0.025,
                 control_hz: float = 1000.0, rig_factory=None, scanner_port: int = 0, rate_hz: float = 25.0,
                 wrist_start_offset_mm=(0.0, 0.0, 0.0), reply_timeout_s: float = 10.0) -> None:
        if not (command_timeout_s > 0 and control_hz > 0 and rate_hz > 0):
            raise ValueError("command_timeout_s, control_hz and rate_hz must be positive")
        if rig_factory is not None and not callable(rig_factory):
            raise TypeError("rig_factory must be callable or None")
        self.settings = {"wrist0_mm": [float(v) for v in np.asarray(wrist0_mm, dtype=float).reshape(3)],
                         "port": int(port), "command_timeout_s": float(command_timeout_s),
                         "control_hz": float(control_hz), "rig_factory": rig_factory,
                         "scanner_port": int(scanner_port), "rate_hz": float(rate_hz),
                         "wrist_start_offset_mm": [float(v) for v in np.asarray(wrist_start_offset_mm,
                                                                                dtype=float).reshape(3)]}
        self.reply_timeout_s = float(reply_timeout_s)
        self.port: int | None = None
        self.scanner_port: int | None = None
        """With a ``rig_factory``: the port the volumes are served on, once started."""
        self._child = None
        self._lock = threading.Lock()

    def start(self) -> "SimulatedRobotServer":
        self._child = child.spawn(_serve, (self.settings,), "echoguide-sim-robot")
        try:
            kind, port, scanner_port = child.receive(*self._child, 120.0, "start", SimulatedRobotServerError)
        except BaseException:
            self.close()
            raise
        if kind != "ready":
            raise SimulatedRobotServerError(f"robot server sent {kind!r} instead of 'ready'")
        self.port = int(port)
        self.scanner_port = None if scanner_port is None else int(scanner_port)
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
        ``braking`` (braking now); with a rig also ``volumes`` (sent), ``tip_error_mm`` (the newest true
        tip error) and ``tip_error_rms_1s_mm`` (over the last second of plant time)."""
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
    import collections

    from echoguide.robot.control import PDController, TargetCommand
    from echoguide.sim.robot import SimulatedPhantom
    from echoguide.stream.codec import TransformMessage, volume_to_image
    from echoguide.stream.robot_bridge import CURRENT_POSE_DEVICE, TARGET_POSE_DEVICE
    from echoguide.stream.transport import IgtlServer

    rig = settings["rig_factory"]() if settings["rig_factory"] is not None else None
    wrist0 = (rig.wrist0_mm + np.asarray(settings["wrist_start_offset_mm"]) if rig is not None
              else np.asarray(settings["wrist0_mm"]))
    plant = SimulatedPhantom(wrist_mm=wrist0, command_timeout_s=settings["command_timeout_s"])
    errors: collections.deque = collections.deque(maxlen=200)  # (plant t, true tip error mm), every 10 steps
    controller = PDController(max_target_age_s=3600.0)  # staleness is the plant watchdog's
    lock = threading.Lock()
    pending: list = []  # the newest set point not yet applied
    stop = threading.Event()
    flags = {"muted": False, "set_points": 0, "last_set_point_s": None, "volumes": 0}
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
        k = 0
        while not stop.is_set():
            k += 1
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
                if rig is not None and k % 10 == 0:
                    tip = rig.kinematics.tip_for_wrist(plant.true_wrist_mm)
                    errors.append((plant._t_s, float(np.linalg.norm(tip - rig.desired_tip_robot(plant._t_s)))))
            if not muted:
                m = np.eye(4)
                m[:3, 3] = state.wrist_mm
                box["server"].broadcast(TransformMessage(device_name=CURRENT_POSE_DEVICE, matrix=m))

    def scanner():
        period = 1.0 / settings["rate_hz"]
        n = 0
        while not stop.is_set():
            t_acq = n * period
            wait = t_acq - (time.perf_counter() - t0)
            if wait > 0 and stop.wait(wait):
                return
            if time.perf_counter() - t0 - t_acq > period:  # fell behind: skip to the present
                n = int((time.perf_counter() - t0) / period) + 1
                continue
            with lock:
                w = plant.true_wrist_mm
            rig.hold(rig.placement_for_wrist(w, t_acq))
            sim = rig.scene.simulate(t_acq, n)
            box["scanner"].broadcast(volume_to_image(sim.volume, timestamp_s=t_acq))
            with lock:
                flags["volumes"] += 1
            n += 1

    def start():
        if rig is not None:
            import numba

            numba.set_num_threads(1)
            rig.scene.simulate(0.0, 0)  # loads the kernels before the clock starts
            box["scanner"] = IgtlServer("127.0.0.1", settings["scanner_port"])
        nonlocal t0
        t0 = time.perf_counter()
        box["server"] = IgtlServer("127.0.0.1", settings["port"], on_message=on_message)
        box["thread"] = threading.Thread(target=loop, name="echoguide-sim-robot", daemon=True)
        box["thread"].start()
        if rig is not None:
            box["scan"] = threading.Thread(target=scanner, name="echoguide-sim-scanner", daemon=True)
            box["scan"].start()
        return ("ready", box["server"].port, box["scanner"].port if rig is not None else None)

    def handle(msg, shm):
        if msg[0] == "log":
            with lock:
                snap = {"t_s": plant._t_s, "wrist_mm": plant.true_wrist_mm.tolist(),
                        "velocity_mm_s": plant._v_mm_s.tolist(), "set_points": flags["set_points"],
                        "last_set_point_s": flags["last_set_point_s"], "watchdog_trips": plant.watchdog_trips,
                        "brake_started_s": plant.brake_started_s, "braking": plant._tripped or plant._braking}
                if rig is not None:
                    e = np.asarray([v for t, v in errors if t >= plant._t_s - 1.0])
                    snap.update(volumes=flags["volumes"], tip_error_mm=errors[-1][1] if errors else None,
                                tip_error_rms_1s_mm=float(np.sqrt(np.mean(e ** 2))) if e.size else None)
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
        for name in ("thread", "scan"):
            if name in box:
                box[name].join(2.0)
        for name in ("server", "scanner"):
            if name in box:
                box[name].close()
