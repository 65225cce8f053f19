"""Pictures of an iteration: a short video (imageio) or a PNG image strip (matplotlib).

Both writers are optional dependencies; :class:`~panda_ilc_env.errors.RenderingUnavailableError`
says which one to install. The MuJoCo renderer is created on the first frame only::

    env = panda_ilc_env.PandaILCEnv(duration=2.0)
    record_iteration(env, "iteration.png", policy=lambda obs, k: [0.3], every=250)
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from numpy.typing import NDArray

from panda_ilc_env.errors import InvalidOptionError, RenderingUnavailableError

__all__ = [
    "VIDEO_SUFFIXES",
    "FrameRecorder",
    "collect_iteration_frames",
    "record_iteration",
    "write_image_strip",
    "write_video",
]

VIDEO_SUFFIXES = (".mp4", ".gif")
"""File suffixes :func:`record_iteration` writes as a video (the rest: ``.png`` image strip)."""

Policy = Callable[[NDArray[np.float32], int], Any]
"""``policy(obs, step) -> torque`` (N·m), or an object with the agent protocol's ``act``."""


class FrameRecorder:
    """Renders RGB frames (uint8, ``height x width x 3``) of a MuJoCo model's state.

    The OpenGL context and renderer are created on the first :meth:`frame` call, so building a
    recorder costs nothing on a machine that never renders.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        *,
        width: int = 480,
        height: int = 360,
        camera: str = "overview",
    ) -> None:
        self.model = model
        self.width, self.height, self.camera = int(width), int(height), camera
        self._renderer: mujoco.Renderer | None = None

    def frame(self, data: mujoco.MjData) -> NDArray[np.uint8]:
        """A new frame of ``data`` seen from :attr:`camera`."""
        if self._renderer is None:
            try:
                self._renderer = mujoco.Renderer(self.model, self.height, self.width)
            except Exception as exc:  # FatalError/ImportError/RuntimeError/ValueError by platform
                raise RenderingUnavailableError(
                    f"could not create a MuJoCo renderer ({type(exc).__name__}: {exc}). Without a "
                    "display set MUJOCO_GL=egl (or osmesa) before mujoco is first imported; "
                    "importing panda_ilc_env first does that."
                ) from exc
        self._renderer.update_scene(data, camera=self.camera)
        return self._renderer.render()

    def close(self) -> None:
        """Free the OpenGL resources (a later :meth:`frame` creates them again)."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def _act(policy: Policy | Any | None, n: int) -> Callable[[NDArray[np.float32], int], Any]:
    if policy is None:
        zero = np.zeros(n, dtype=np.float32)
        return lambda obs, k: zero
    act = getattr(policy, "act", None)
    if callable(act):
        return act
    if callable(policy):
        return policy
    raise InvalidOptionError(
        f"policy must be None (zero torque), a function policy(obs, step) -> torque, or an agent "
        f"with act(obs, step); got {type(policy).__name__}"
    )


def collect_iteration_frames(
    env: gym.Env[Any, Any],
    policy: Policy | Any | None = None,
    *,
    every: int = 100,
    seed: int | None = None,
    width: int = 480,
    height: int = 360,
) -> tuple[list[NDArray[np.uint8]], NDArray[np.float64]]:
    """Run one iteration of ``env`` and render it every ``every`` control steps (and at t = T).

    ``env`` may be wrapped; it is reset (unseeded: the next iteration) and run to its end. An
    agent's ``start_iteration``/``end_iteration`` hooks are called if it has them.

    Returns:
        The frames, and the time (s) of each frame.
    """
    if every < 1:
        raise InvalidOptionError(f"every must be a positive number of steps, got {every}")
    base: Any = env.unwrapped  # a PandaILCEnv (or any env with MuJoCo model/data and dt)
    act = _act(policy, int(base.action_space.shape[0]))
    recorder = FrameRecorder(base.model, width=width, height=height)
    obs, _ = env.reset(seed=seed)
    start_hook = getattr(policy, "start_iteration", None)
    if callable(start_hook):
        start_hook(env)
    frames = [recorder.frame(base.data)]
    times = [0.0]
    step = 0
    info: dict[str, Any] = {}
    try:
        while True:
            obs, _, terminated, truncated, info = env.step(act(obs, step))
            step += 1
            done = terminated or truncated
            if step % every == 0 or done:
                frames.append(recorder.frame(base.data))
                times.append(step * float(base.dt))
            if done:
                break
    finally:
        recorder.close()
    end_hook = getattr(policy, "end_iteration", None)
    if callable(end_hook) and "episode_metrics" in info:
        end_hook(env, dict(info["episode_metrics"]))
    return frames, np.asarray(times)


def write_video(frames: Sequence[NDArray[np.uint8]], path: str | Path, fps: float = 25.0) -> Path:
    """Write ``frames`` as a video (``.mp4`` needs imageio-ffmpeg, ``.gif`` only imageio)."""
    try:
        import imageio.v3 as iio
    except ImportError as exc:
        raise RenderingUnavailableError(
            "writing a video needs imageio (pip install imageio imageio-ffmpeg); or write a .png "
            "image strip, which needs matplotlib"
        ) from exc
    path = Path(path)
    if path.suffix.lower() == ".gif":
        iio.imwrite(path, np.stack(frames), duration=1000.0 / fps, loop=0)
    else:
        iio.imwrite(path, np.stack(frames), fps=fps)
    return path


def write_image_strip(
    frames: Sequence[NDArray[np.uint8]],
    path: str | Path,
    *,
    times: Sequence[float] | None = None,
    columns: int = 6,
    title: str | None = None,
) -> Path:
    """Write ``frames`` as one PNG grid, each frame labelled with its time (s)."""
    try:
        # The object-oriented API: no pyplot, so a user's backend and open figures are untouched.
        from matplotlib.figure import Figure
    except ImportError as exc:
        raise RenderingUnavailableError(
            "writing an image strip needs matplotlib (pip install matplotlib); or write an .mp4 "
            "or .gif video, which needs imageio"
        ) from exc
    if not frames:
        raise InvalidOptionError("no frames to write")
    cols = max(1, min(int(columns), len(frames)))
    rows = math.ceil(len(frames) / cols)
    h, w = frames[0].shape[:2]
    fig = Figure(figsize=(2.4 * cols, 2.4 * rows * h / w + (0.4 if title else 0.0)))
    axes = fig.subplots(rows, cols, squeeze=False)
    for i, ax in enumerate(axes.flat):
        ax.axis("off")
        if i < len(frames):
            ax.imshow(frames[i])
            if times is not None:
                ax.set_title(f"t = {times[i]:.3f} s", fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    return path


def record_iteration(
    env: gym.Env[Any, Any],
    path: str | Path,
    policy: Policy | Any | None = None,
    *,
    every: int = 100,
    seed: int | None = None,
    fps: float = 25.0,
    columns: int = 6,
    width: int = 480,
    height: int = 360,
) -> Path:
    """Run one iteration and save it: a video for ``.mp4``/``.gif``, an image strip for ``.png``.

    Raises:
        InvalidOptionError: an unsupported file suffix (the valid ones are listed).
        RenderingUnavailableError: no OpenGL context, or the writer's package is not installed.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (*VIDEO_SUFFIXES, ".png"):
        raise InvalidOptionError(
            f"cannot write {path.name!r}: valid suffixes are {[*VIDEO_SUFFIXES, '.png']}"
        )
    frames, times = collect_iteration_frames(
        env, policy, every=every, seed=seed, width=width, height=height
    )
    if suffix in VIDEO_SUFFIXES:
        return write_video(frames, path, fps=fps)
    base: Any = env.unwrapped
    title = f"{base.task.name}: iteration {base.iteration}"
    return write_image_strip(frames, path, times=times.tolist(), columns=columns, title=title)
