"""rgb_array frames through mujoco.Renderer (headless EGL) and the iteration picture helper."""

from __future__ import annotations

import os
import subprocess
import sys

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import panda_ilc_env
from panda_ilc_env import InvalidOptionError, RenderingUnavailableError
from panda_ilc_env.rendering import (
    FrameRecorder,
    collect_iteration_frames,
    record_iteration,
    write_image_strip,
    write_video,
)


def _gl_available() -> bool:
    model = mujoco.MjModel.from_xml_string("<mujoco/>")
    try:
        mujoco.Renderer(model, 16, 16).close()
    except Exception:
        return False
    return True


needs_gl = pytest.mark.skipif(not _gl_available(), reason="no OpenGL (EGL) context available")


@needs_gl
def test_rgb_array_frames() -> None:
    env = gym.make("PandaILC-v0", duration=0.05, render_mode="rgb_array", width=160, height=120)
    env.reset(seed=0)
    assert env.unwrapped._renderer is None  # created lazily, on the first render()
    first = env.render()
    assert first.dtype == np.uint8 and first.shape == (120, 160, 3)
    assert first.std() > 5  # a picture, not a blank buffer
    for _ in range(50):
        env.step(np.array([0.7], dtype=np.float32))
    assert env.render().shape == (120, 160, 3)
    env.close()
    assert env.unwrapped._renderer is None


def test_render_without_render_mode_returns_none(make_env) -> None:
    env = make_env()
    env.reset(seed=0)
    with pytest.warns(UserWarning, match="render_mode"):
        assert env.render() is None
    assert env._renderer is None


@needs_gl
def test_frames_follow_the_motion() -> None:
    env = panda_ilc_env.PandaILCEnv(duration=0.5, no_upper_bound=True)
    agent_calls: list[str] = []

    class Pusher:
        def start_iteration(self, env) -> None:
            agent_calls.append("start")

        def act(self, obs, step):
            return np.array([0.7], dtype=np.float32)

        def end_iteration(self, env, metrics) -> None:
            agent_calls.append(f"end {metrics['max_abs_torque']:.1f}")

    frames, times = collect_iteration_frames(env, Pusher(), every=100, width=96, height=72)
    assert len(frames) == 6 and times.tolist() == pytest.approx([0, 0.1, 0.2, 0.3, 0.4, 0.5])
    assert all(f.shape == (72, 96, 3) and f.dtype == np.uint8 for f in frames)
    assert np.abs(frames[-1].astype(int) - frames[0].astype(int)).mean() > 0.5  # the arm moved
    assert agent_calls == ["start", "end 0.7"]


@needs_gl
def test_record_iteration_writes_a_png_strip(tmp_path) -> None:
    pytest.importorskip("matplotlib")
    import matplotlib.image

    env = gym.make("PandaILC-v0", duration=0.05)
    out = record_iteration(env, tmp_path / "it.png", every=10, width=96, height=72, columns=3)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = matplotlib.image.imread(out)
    assert img.ndim == 3 and img.shape[1] > img.shape[0]  # 6 frames in 2 rows of 3
    assert env.unwrapped.memory.last().iteration == 0  # it ran one whole iteration


@needs_gl
def test_record_iteration_writes_a_video_when_imageio_is_installed(tmp_path) -> None:
    pytest.importorskip("imageio")
    out = record_iteration(
        panda_ilc_env.PandaILCEnv(duration=0.05), tmp_path / "it.gif", every=10, width=64, height=48
    )
    assert out.stat().st_size > 0


def test_missing_writers_give_a_clear_error(tmp_path, monkeypatch) -> None:
    frames = [np.zeros((8, 8, 3), dtype=np.uint8)] * 2
    monkeypatch.setitem(sys.modules, "imageio", None)
    monkeypatch.setitem(sys.modules, "imageio.v3", None)
    with pytest.raises(RenderingUnavailableError, match="pip install imageio"):
        write_video(frames, tmp_path / "x.mp4")
    monkeypatch.setitem(sys.modules, "matplotlib.figure", None)
    with pytest.raises(RenderingUnavailableError, match="pip install matplotlib"):
        write_image_strip(frames, tmp_path / "x.png")


def test_bad_requests_are_refused(make_env, tmp_path) -> None:
    env = make_env()
    with pytest.raises(InvalidOptionError, match=r"\.png"):
        record_iteration(env, tmp_path / "x.jpeg")
    with pytest.raises(InvalidOptionError, match="positive"):
        collect_iteration_frames(env, every=0)
    with pytest.raises(InvalidOptionError, match="policy"):
        collect_iteration_frames(env, policy=42)
    with pytest.raises(InvalidOptionError, match="no frames"):
        write_image_strip([], tmp_path / "x.png")


def test_recorder_is_lazy() -> None:
    model = mujoco.MjModel.from_xml_path(str(panda_ilc_env.MODEL_PATH))
    rec = FrameRecorder(model)
    assert rec._renderer is None
    rec.close()  # nothing to free


def test_render_without_an_opengl_backend_explains_the_fix() -> None:
    code = (
        "import numpy as np, panda_ilc_env\n"
        "from panda_ilc_env import RenderingUnavailableError\n"
        "env = panda_ilc_env.PandaILCEnv(duration=0.05, render_mode='rgb_array')\n"
        "env.reset(seed=0)\n"
        "try:\n"
        "    env.render()\n"
        "except RenderingUnavailableError as exc:\n"
        "    print('MUJOCO_GL=egl' in str(exc))\n"
    )
    env = {**os.environ, "MUJOCO_GL": "disable"}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "True"
