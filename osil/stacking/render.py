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


def side_by_side(left, right, titles: tuple[str, str] | None = None, gap: int = 4
                 ) -> list[np.ndarray]:
    """Two frame sequences as one: ``left[i]`` beside ``right[i]``, the shorter sequence
    holding its last frame; ``titles`` are written in a bar above each half. The frames of a
    sequence share one shape; the two halves may differ in width, not in height."""
    if not len(left) or not len(right):
        raise ValueError("side_by_side needs at least one frame on each side")
    h = {np.asarray(f).shape[0] for f in (*left, *right)}
    if len(h) != 1:
        raise ValueError(f"frames of different heights {sorted(h)}: render both sides at one "
                         "height")
    n = max(len(left), len(right))
    bar = 18 if titles else 0
    out = []
    for i in range(n):
        a = np.asarray(left[min(i, len(left) - 1)], np.uint8)
        b = np.asarray(right[min(i, len(right) - 1)], np.uint8)
        sep = np.full((a.shape[0], gap, 3), 255, np.uint8)
        img = np.concatenate([a, sep, b], axis=1)
        if titles:
            img = np.concatenate([np.full((bar, img.shape[1], 3), 255, np.uint8), img], axis=0)
            img = _write(img, [(4, 2, titles[0]), (a.shape[1] + gap + 4, 2, titles[1])])
        out.append(img)
    return out


def _write(img: np.ndarray, texts) -> np.ndarray:
    """``img`` with each ``(x, y, text)`` written in black."""
    from PIL import Image, ImageDraw

    pil = Image.fromarray(img)
    draw = ImageDraw.Draw(pil)
    for x, y, text in texts:
        draw.text((x, y), text, fill=(0, 0, 0))
    return np.asarray(pil)
