"""Offscreen rendering of the stacking environment (frames and videos).

MuJoCo picks its OpenGL backend from ``MUJOCO_GL`` when ``dm_control`` is first imported;
``osil.stacking`` sets ``MUJOCO_GL=egl`` unless it is already set.  :func:`gl_available`
tells whether offscreen rendering works in this process (tests skip otherwise, with
:func:`gl_unavailable_reason` as the reason).

Cameras of the arena: ``front`` (default; the whole table, all blocks and the gripper),
``top`` and ``side``; the Fetch model adds ``fetch/head_camera_rgb`` and
``fetch/gripper_camera_rgb``.
"""

from __future__ import annotations

import functools
import os

import numpy as np

DEFAULT_CAMERA = "front"


@functools.lru_cache(maxsize=1)
def _probe() -> str | None:
    """``None`` if offscreen rendering works, else the reason it does not."""
    backend = os.environ.get("MUJOCO_GL", "")
    try:
        from dm_control import mujoco as dm_mujoco

        physics = dm_mujoco.Physics.from_xml_string(
            "<mujoco><worldbody><light pos='0 0 1'/><geom type='sphere' size='.1'/>"
            "</worldbody></mujoco>"
        )
        img = physics.render(height=16, width=16)
        physics.free()
        if img.shape != (16, 16, 3):
            return f"MUJOCO_GL={backend!r}: unexpected frame shape {img.shape}"
        return None
    except Exception as e:  # any GL failure: missing libEGL, no device, no OSMesa, ...
        return f"offscreen rendering unavailable with MUJOCO_GL={backend!r}: {e!r}"


def gl_available() -> bool:
    return _probe() is None


def gl_unavailable_reason() -> str:
    return _probe() or ""


def frame(env, camera: str | int = DEFAULT_CAMERA, *, height: int = 480, width: int = 640):
    """RGB frame (height, width, 3) uint8 of ``env``'s current state."""
    reason = _probe()
    if reason:
        raise RuntimeError(reason)
    return np.asarray(env.physics.render(height=height, width=width, camera_id=camera))


def rollout_frames(env, policy, *, camera=DEFAULT_CAMERA, every: int = 1, height=240,
                   width=320, max_steps=None) -> list[np.ndarray]:
    """Reset ``env``, run ``policy(timestep)`` until the episode ends, collect frames."""
    ts = env.reset()
    frames = [frame(env, camera, height=height, width=width)]
    t = 0
    while not ts.last() and (max_steps is None or t < max_steps):
        ts = env.step(policy(ts))
        t += 1
        if t % every == 0 or ts.last():
            frames.append(frame(env, camera, height=height, width=width))
    return frames


def video(frames, path: str | os.PathLike, *, fps: float = 25.0) -> str:
    """Write ``frames`` (a list of (H, W, 3) uint8 arrays) to ``path``.

    ``.gif`` always works with imageio; other formats (``.mp4``) need imageio's ffmpeg
    or pyav plugin -- without one the video is written as a GIF next to ``path`` (same
    name, ``.gif`` suffix) and a warning is issued.  Returns the path written.
    """
    import imageio.v2 as imageio

    path = os.fspath(path)
    frames = [np.asarray(f, dtype=np.uint8) for f in frames]
    if not frames:
        raise ValueError("no frames")
    if not path.lower().endswith(".gif"):
        try:
            imageio.mimsave(path, frames, fps=fps)
            return path
        except (ValueError, ImportError, RuntimeError) as e:
            import warnings

            path = os.path.splitext(path)[0] + ".gif"
            warnings.warn(f"no video plugin for this format ({e}); writing {path}", stacklevel=2)
    imageio.mimsave(path, frames, duration=1000.0 / fps, loop=0)
    return path
