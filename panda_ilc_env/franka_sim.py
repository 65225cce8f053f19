"""franky-sim's simulated Franka FR3, served on this machine for ``PandaILCFranka-v0``.

:class:`FrankaSimulator` runs franky-sim's MuJoCo FR3 (its own model, not this package's: dry
friction 1.137 N·m on joints 1-4) behind the libfranka network protocol on a loopback address,
in a background thread of this process, and records the simulator's **true** joint positions
(read from its MuJoCo data after every physics step, keyed by the robot time the state carries)
so that safety can be checked on what the robot did rather than on what the controller saw.
:class:`FrankaSimulatorProcess` serves the same simulator from a process of its own: in the
controller's process the simulator shares the interpreter, so its clock slows with the
controller and a busy machine shows few late cycles; in its own process it keeps the robot's
time, as a real arm does, and the controller's late cycles are the machine's.
franky-sim is imported when a simulator is built (``pip install 'panda-ilc[robot]'``).
"""

from __future__ import annotations

import ipaddress
import multiprocessing
import threading
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from panda_ilc_env.errors import InvalidOptionError, RobotUnavailableError
from panda_ilc_env.task import START_QPOS

__all__ = ["SIM_FRICTION", "FrankaSimulator", "FrankaSimulatorProcess"]

SIM_FRICTION = 1.137
"""Dry friction (N·m) of joints 1-4 in franky-sim's FR3 model (``frictionloss``)."""


def _is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class FrankaSimulator:
    """franky-sim's FR3 on ``host`` (a loopback address), stepped in a background thread.

    Use as a context manager; ``host`` is what ``PandaILCFranka-v0`` connects to.

    Args:
        initial_qpos: the simulated arm's pose at start-up (rad, 7 joints).
        host: a loopback address to serve on (default 127.0.0.1).
        realtime: ``True`` paces the simulation at (at most) 1 kHz of wall time, ``False`` runs
            it as fast as the machine allows.
    """

    def __init__(
        self,
        initial_qpos: Sequence[float] | None = None,
        *,
        host: str = "127.0.0.1",
        realtime: bool = True,
    ) -> None:
        if not _is_loopback(host):
            raise InvalidOptionError(
                f"the simulator serves on a loopback address only (127.x.y.z), got {host!r}"
            )
        q0 = START_QPOS if initial_qpos is None else np.asarray(initial_qpos, float)
        if q0.shape != (7,) or not np.isfinite(q0).all():
            raise InvalidOptionError(f"initial_qpos must be 7 finite angles (rad), got {q0}")
        self.host = host
        self.initial_qpos = q0.copy()
        self.realtime = bool(realtime)
        self._lock = threading.Lock()
        self._times: list[int] = []
        self._q: list[NDArray[np.float64]] = []
        self._sim: Any = None
        self._server: Any = None
        self._robot: Any = None

    def __enter__(self) -> FrankaSimulator:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> None:
        """Build the simulation, bind the server and start stepping it."""
        try:
            from franky_sim import SimulationServer
            from franky_sim.mujoco_simulator import MujocoSimulator
        except ImportError as exc:
            raise RobotUnavailableError(
                f"the simulated robot needs franky-sim: pip install 'panda-ilc[robot]' ({exc})"
            ) from None
        sim = MujocoSimulator()
        sim.init()
        self._robot = sim.add_robot(initial_q=tuple(self.initial_qpos))
        server = SimulationServer(sim, hostname_candidates=[self.host])
        server.init()
        self._sim, self._server = sim, server
        self._robot_server = server.robot_servers[0]
        sim.register_post_step_callback(self._record)
        server.run_async(True if self.realtime else False)

    def _record(self, sim: Any) -> None:
        # Runs after each physics step, before the server sends that step's state, whose
        # robot time (libfranka's) is the server's message counter.
        ms = int(getattr(self._robot_server, "_FrankaServer__message_id", -1))
        data, addrs = sim.data, self._robot._qpos_addrs
        q = np.array([data.qpos[a] for a in addrs])
        with self._lock:
            self._times.append(ms)
            self._q.append(q)

    def true_positions(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Robot time (s) and true joint positions (rad, ``(N, 7)``) of every physics step so far
        (robot time restarts at 0 on each new connection)."""
        with self._lock:
            t = np.asarray(self._times, dtype=np.float64) * 1e-3
            q = np.asarray(self._q, dtype=np.float64).reshape(-1, 7)
        return t, q

    def true_violation(
        self, trajectory: dict[str, NDArray[np.float64]], joints: Sequence[int]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """How far (rad, > 0 past a bound) the true position of the 1-based ``joints`` went past
        the bounds of ``trajectory`` (:meth:`PandaILCFrankaEnv.trajectory`) at every physics
        step between its first and last robot time; returns (robot time s, violation rad).

        A physics step between samples k and k+1 is held to the tighter of their two bounds.
        """
        rt = np.asarray(trajectory["robot_time"], dtype=np.float64)
        last = len(rt) - 1
        t, q = self.true_positions()
        inside = (t >= rt[0] - 1e-9) & (t <= rt[-1] + 1e-9)
        t = t[inside]
        q = q[inside][:, np.asarray(joints, dtype=np.intp) - 1]
        k = np.clip(np.searchsorted(rt, t + 1e-9, side="right") - 1, 0, last)
        k2 = np.minimum(k + 1, last)
        up, lo = trajectory["upper"], trajectory["lower"]
        upper = np.minimum(up[k], up[k2])
        lower = np.maximum(lo[k], lo[k2])
        return t, np.maximum(q - upper, lower - q).max(axis=1)

    def clear_record(self) -> None:
        """Drop the recorded true positions (they grow by 7 floats per ms)."""
        with self._lock:
            self._times.clear()
            self._q.clear()

    def pause(self) -> None:
        """Stop stepping and sending states (the robot goes silent, as on a lost link)."""
        if self._server is not None:
            self._server.running = False
            thread = self._server.async_thread
            if thread is not None:
                thread.join()

    def stop(self) -> None:
        """Stop the simulation and close the server."""
        if self._server is not None:
            self._server.cleanup()
            self._server = None
        if self._sim is not None:
            self._sim.cleanup()
            self._sim = None


def _serve(conn: Any, initial_qpos: NDArray[np.float64], host: str, realtime: bool) -> None:
    """The child process of :class:`FrankaSimulatorProcess`: a simulator and its requests."""
    sim = FrankaSimulator(initial_qpos.tolist(), host=host, realtime=realtime)
    try:
        sim.start()
    except BaseException as exc:  # the parent re-raises it in its own words
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        return
    conn.send(("ready", None))
    try:
        while True:
            try:
                request = conn.recv()
            except EOFError:  # the parent is gone: nothing to serve
                break
            if request == "positions":
                conn.send(("ok", sim.true_positions()))
            elif request == "clear":
                sim.clear_record()
                conn.send(("ok", None))
            elif request == "pause":
                sim.pause()
                conn.send(("ok", None))
            else:  # "stop"
                break
    finally:
        sim.stop()
        conn.close()


class FrankaSimulatorProcess(FrankaSimulator):
    """:class:`FrankaSimulator` served from a process of its own (same arguments and methods).

    The simulator's clock then does not slow with the controller: a controller that is late
    misses the robot's cycles (franky holds the last torque, up to its 50 ms watchdog) as on a
    real arm. The true positions are fetched from the child on request.
    """

    _START_TIMEOUT = 60.0
    """Seconds the child may take to import franky-sim and bind its server."""

    def __init__(
        self,
        initial_qpos: Sequence[float] | None = None,
        *,
        host: str = "127.0.0.1",
        realtime: bool = True,
    ) -> None:
        super().__init__(initial_qpos, host=host, realtime=realtime)
        self._conn: Any = None
        self._proc: Any = None

    def start(self) -> None:
        """Spawn the simulator's process and wait until it serves."""
        ctx = multiprocessing.get_context("spawn")  # no forked copy of this process's threads
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(
            target=_serve, args=(child, self.initial_qpos, self.host, self.realtime), daemon=True
        )
        self._proc.start()
        child.close()
        if not self._conn.poll(self._START_TIMEOUT):
            self._kill()
            raise RobotUnavailableError(
                f"the simulator process did not start within {self._START_TIMEOUT:.0f} s"
            )
        try:
            status, message = self._conn.recv()
        except EOFError:  # the child died before it said anything (spawn runs __main__ again)
            status, message = (
                "error",
                (
                    "it exited at start-up (a script that starts it needs an "
                    "`if __name__ == '__main__':` guard)"
                ),
            )
        if status != "ready":
            self._kill()
            raise RobotUnavailableError(f"the simulator process failed to start: {message}")

    def _ask(self, request: str) -> Any:
        conn = self._conn
        if conn is None:
            raise RobotUnavailableError("the simulator process is not running (call start())")
        conn.send(request)
        _, value = conn.recv()
        return value

    def true_positions(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Robot time (s) and true joint positions (rad, ``(N, 7)``), from the child."""
        t, q = self._ask("positions")
        return np.asarray(t, dtype=np.float64), np.asarray(q, dtype=np.float64).reshape(-1, 7)

    def clear_record(self) -> None:
        """Drop the child's recorded true positions."""
        self._ask("clear")

    def pause(self) -> None:
        """Stop stepping and sending states (the robot goes silent, as on a lost link)."""
        self._ask("pause")

    def _kill(self) -> None:
        proc = self._proc
        if proc is not None:
            proc.kill()
            proc.join(5.0)
        self._proc = None
        self._conn = None

    def stop(self) -> None:
        """Stop the simulator and its process."""
        conn = self._conn
        if conn is not None:
            try:
                conn.send("stop")
            except (BrokenPipeError, OSError):
                pass
            self._proc.join(10.0)
        self._kill()
