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
        frames = [_pad_to_macro_blocks(f) for f in frames]
        try:
            imageio.mimsave(path, frames, fps=fps)
            return path
        except (ValueError, ImportError, RuntimeError) as e:
            import warnings

            path = os.path.splitext(path)[0] + ".gif"
            warnings.warn(f"no video plugin for this format ({e}); writing {path}", stacklevel=2)
    imageio.mimsave(path, frames, duration=1000.0 / fps, loop=0)
    return path


# H.264 codes 16 x 16 macro blocks: ffmpeg would rescale any other size (blurring the frame and
# warning); the frame is padded with its edge pixels instead.
_MACRO_BLOCK = 16


def _pad_to_macro_blocks(img: np.ndarray) -> np.ndarray:
    h, w = img.shape[:2]
    ph, pw = -h % _MACRO_BLOCK, -w % _MACRO_BLOCK
    if not (ph or pw):
        return img
    return np.pad(img, ((0, ph), (0, pw), (0, 0)), mode="edge")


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


def block_pixels(env, camera: str | int = DEFAULT_CAMERA, *, height: int, width: int,
                 cam=None) -> np.ndarray:
    """(B, 2) pixel coordinates (x right, y down) where the centre of each block of ``env``
    projects in a ``height`` x ``width`` frame from ``camera``; ``cam``: a ``dm_control``
    ``Camera`` of that size to reuse."""
    from dm_control.mujoco.engine import Camera

    cam = cam or Camera(env.physics, height=height, width=width, camera_id=camera)
    pos = np.asarray(env.task.observe()["block_pos"], float)  # (B, 3)
    xyw = np.c_[pos, np.ones(len(pos))] @ cam.matrix.T  # (B, 3) homogeneous pixels
    return xyw[:, :2] / xyw[:, 2:3]


def lettered_key_frames(layout: str, seed: int, noise_std: float = 0.0, height: int = 360,
                        width: int = 480, camera: str = "front") -> list[dict]:
    """The key frames of one scripted demonstration (the start and the end of every stage;
    appendix Figures 10 and 11, left halves), each a dict with ``label``, ``step``, ``image``
    and ``pixels`` (:func:`block_pixels`, to letter the blocks: :func:`plot_key_frames`). Raises
    ``RuntimeError`` without offscreen GL."""
    from dm_control.mujoco.engine import Camera

    from osil.stacking.world.demonstrator import ScriptedPolicy
    from osil.stacking.world.task import load

    rng = np.random.default_rng(seed)
    env = load(layout, seed=rng)
    policy = ScriptedPolicy.for_env(env, noise_std=noise_std, rng=rng)
    lay = env.task.layout
    ts = env.reset()
    cam = Camera(env.physics, height=height, width=width, camera_id=camera)

    def shot(label: str, step: int) -> dict:
        return {"label": label, "step": step,
                "image": frame(env, camera, height=height, width=width),
                "pixels": block_pixels(env, camera, height=height, width=width, cam=cam)}

    frames = [shot("start", 0)]
    done, t = 0, 0
    while not ts.last():
        ts = env.step(policy(ts.observation))
        t += 1
        now = env.task.stages_completed()
        while now > done:
            src, dst = lay.stages[done]
            done += 1
            frames.append(shot(f"stage {done}: {chr(97 + src)} on {chr(97 + dst)} (step {t})",
                               t))
    env.close()
    return frames


def key_frames_table(frames):
    """What :func:`plot_key_frames` writes over the rendered frames: one row per key frame and
    block with the frame's ``label`` and ``step``, the block's ``letter`` and its ``x``, ``y``
    in pixels (``width`` x ``height`` of the frame)."""
    import pandas as pd

    rows = []
    for i, f in enumerate(frames):
        h, w = f["image"].shape[:2]
        for b, (x, y) in enumerate(np.asarray(f["pixels"])):
            rows.append({"frame": i, "label": f["label"], "step": f["step"],
                         "letter": chr(97 + b), "x": round(float(x), 1),
                         "y": round(float(y), 1), "width": w, "height": h})
    return pd.DataFrame(rows)


def plot_key_frames(frames, title: str = "", cols: int = 4, letters=None):
    """A grid of key frames (:func:`lettered_key_frames`) with each block's letter written on
    it (white with a black outline, from ``letters``, a :func:`key_frames_table`, or the
    frames' own ``pixels``)."""
    import matplotlib.patheffects as pe
    import matplotlib.pyplot as plt

    rows = -(-len(frames) // cols)
    h, w = frames[0]["image"].shape[:2]
    fig, axes = plt.subplots(rows, cols, figsize=(3.4 * cols, (3.4 * h / w + 0.3) * rows + 0.4),
                             squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    for i, (ax, f) in enumerate(zip(axes.flat, frames)):
        ax.imshow(f["image"])
        if letters is not None:
            sel = letters[letters["frame"] == i]
            marks = zip(sel["letter"], sel["x"], sel["y"])
        else:
            marks = ((chr(97 + b), x, y) for b, (x, y) in enumerate(np.asarray(f["pixels"])))
        for letter, x, y in marks:
            if 0 <= x < w and 0 <= y < h:
                ax.text(x, y, letter, ha="center", va="center", fontsize=8, weight="bold",
                        color="white",
                        path_effects=[pe.withStroke(linewidth=2.2, foreground="black")])
        ax.set_title(f["label"], fontsize=9)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig
