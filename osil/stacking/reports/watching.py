"""One episode watched (Figures 4, 8-11): :func:`watch_episode` runs one episode of the main
evaluation through the evaluation's own loop (the same states, actions, outcome and stage
boundaries; tested), keeping the attention weights of every step, the demonstration frames each
ensemble copy embedded and, with ``render=True``, a frame per step; :func:`replay_demonstration`
re-runs the collection of a stored demonstration to render it (checked against the stored one)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from osil.config import load_config, seed_for
from osil.data.hdf5 import StoredDemo
from osil.stacking.config import StackingConfig
from osil.stacking.data.dataset import BLOCK_KEY, layout_of
from osil.stacking.learning import evaluation, lockstep, network
from osil.stacking.learning.policy import collate_demos
from osil.stacking.world.layouts import Layout


@dataclass
class Watched:
    """One episode watched step by step (:func:`watch_episode`)."""

    row: dict  # as run_lockstep's row; stage_ends: the step at which each stage completed
    attention: dict[str, np.ndarray]  # name -> (steps, K, ...) weights at every step
    demo_frames: np.ndarray  # (K, T') demonstration frame of each embedded frame, -1 = padding
    demo_stage_ends: list[int]  # the conditioning demonstration's stage-end frames
    demo_length: int  # frames of the conditioning demonstration
    observations: dict[str, np.ndarray]  # name -> (steps + 1, ...) every observation
    actions: np.ndarray  # (steps, 4) the actions taken
    frames: list[np.ndarray] = field(default_factory=list)  # rendered: before each step + final


def embedded_frames(net: network.StackingPolicyNet, demo: StoredDemo, copies: int, seed: int
                    ) -> np.ndarray:
    """``(K, T')`` the demonstration frame behind each frame the network embeds for ``demo``
    when :func:`osil.stacking.learning.policy.embed_each` draws with ``seed`` (-1: padding); K =
    ``copies`` for the full demonstration, 1 for the snapshot and the final state.

    The frame selection depends on the demonstration's length and stage ends and on the
    generator only, so selecting from a demonstration whose every frame holds its own index
    recovers the indices."""
    d, ends = collate_demos([demo])
    T = d.blocks.shape[1]
    index = torch.arange(T, dtype=torch.float64).view(1, T, 1, 1).expand(*d.blocks.shape)
    tagged = network.DemoBatch(index.to(d.blocks.dtype).clone(), d.robot, d.mask, d.block_mask)
    g = torch.Generator().manual_seed(int(seed))  # as embed_each
    sel = net.prepare_demo(tagged, g, copies, ends)
    frames = sel.blocks[:, :, 0, 0].round().long()  # (K, T')
    return torch.where(sel.mask, frames, -1).numpy()


class _Watcher(lockstep.EpisodeObserver):
    """Keeps the attention weights of every step and, with ``render``, a frame before every
    step and one after the last."""

    def __init__(self, render: bool, camera: str, height: int, width: int, letters: bool):
        self.render, self.view = render, (camera, height, width, letters)
        self.maps: dict[str, list[np.ndarray]] = {}
        self.frames: list[np.ndarray] = []

    def begin(self, slot, e, env):
        self.shoot = Shooter(env, *self.view)

    def before_act(self, slots, envs):
        if self.render:
            self.frames.append(self.shoot())

    def after_act(self, actor, slots):
        for name, w in actor.policy.acting_net.attention_maps().items():
            if not name.startswith("neighbourhood/"):  # those belong to the embedding
                self.maps.setdefault(name, []).append(w.float().cpu().numpy())

    def end(self, slot, e, env, row):
        if self.render:
            self.frames.append(self.shoot())


def watch_episode(spec: evaluation.NetSpec, episode: Mapping, render: bool = False,
                  camera: str = "front", height: int = 240, width: int = 320,
                  label_blocks: bool = True) -> Watched:
    """Run ``episode`` (an entry of :func:`osil.stacking.learning.evaluation.make_episodes`)
    with the policy of ``spec`` through the evaluation's own loop
    (:func:`~osil.stacking.learning.lockstep.run_lockstep`, recording), keeping every step's
    attention weights (all K ensemble copies) and, with ``render``, a frame before every step
    and one after the last (blocks lettered when ``label_blocks``)."""
    actor = spec.actor([dict(episode)])
    watcher = _Watcher(render, camera, height, width, label_blocks)
    (row,), _ = lockstep.run_lockstep(actor, [dict(episode)], batch_envs=1, record=True,
                                      observer=watcher)
    trajectory = row.pop("trajectory")
    demo_seed = seed_for(spec.seed, "episode", int(episode["seed"]))  # as the actor's
    demo = episode["demo"]
    return Watched(row, {n: np.stack(v) for n, v in watcher.maps.items()},
                   embedded_frames(actor.policy.net, demo, spec.copies, demo_seed),
                   [int(x) for x in demo.extras.get("stage_ends", ())],
                   int(demo.obs[BLOCK_KEY].shape[0]), trajectory["observations"],
                   trajectory["actions"], watcher.frames)


def label_block_letters(env, img: np.ndarray, camera: str = "front", cam=None) -> np.ndarray:
    """``img`` (a frame of ``env``'s current state from ``camera``) with each block's letter
    drawn where the block's centre projects; ``cam``: a ``dm_control`` ``Camera`` of that size
    to reuse (one is made otherwise)."""
    from PIL import Image, ImageDraw

    from osil.stacking.world.render import block_pixels

    h, w = img.shape[:2]
    pix = block_pixels(env, camera, height=h, width=w, cam=cam)  # (N, 2)
    out = Image.fromarray(np.ascontiguousarray(img))
    draw = ImageDraw.Draw(out)
    for i, (x, y) in enumerate(pix):
        draw.text((float(x) - 3, float(y) - 6), chr(ord("a") + i), fill=(255, 255, 255),
                  stroke_width=2, stroke_fill=(0, 0, 0))
    return np.asarray(out)


class Shooter:
    """Renders ``env`` from ``camera`` (the blocks lettered when ``letters``), one camera
    for the whole episode."""

    def __init__(self, env, camera: str, height: int, width: int, letters: bool):
        self.env, self.camera, self.h, self.w, self.letters = env, camera, height, width, letters
        self.cam = None

    def __call__(self) -> np.ndarray:
        from dm_control.mujoco.engine import Camera

        from osil.stacking.world.render import frame

        img = frame(self.env, self.camera, height=self.h, width=self.w)
        if not self.letters:
            return img
        if self.cam is None:
            self.cam = Camera(self.env.physics, height=self.h, width=self.w,
                              camera_id=self.camera)
        return label_block_letters(self.env, img, self.camera, self.cam)


def key_frames(watched: Watched) -> list[tuple[str, np.ndarray]]:
    """The rendered frames at the start and at each completed stage of a watched episode
    (appendix Figures 10-11, right halves)."""
    if not watched.frames:
        raise ValueError("the episode was watched without render=True: no frames to pick")
    lay = layout_of(watched.row["task"])
    start = int(watched.row.get("start_stage", 0))
    out = [("start", watched.frames[0])]
    for j, step in enumerate(watched.row["stage_ends"]):
        src, dst = lay.stages[start + j]
        out.append((f"stage {start + j + 1}: {chr(97 + src)} on {chr(97 + dst)} (step {step})",
                    watched.frames[min(step, len(watched.frames) - 1)]))
    if not watched.row["success"]:
        out.append((f"end: {watched.row['outcome']} (step {watched.row['steps']})",
                    watched.frames[-1]))
    return out


def replay_demonstration(cfg: StackingConfig, split: str, task: str, index: int,
                         stored: StoredDemo | None = None, render: bool = True,
                         camera: str = "front", height: int = 240, width: int = 320,
                         label_blocks: bool = True) -> list[np.ndarray]:
    """Frames of stored demonstration ``index`` of ``task`` in the ``split`` file of ``cfg``'s
    data, made by running its collection shard again (same seeds, the attempts before it
    included) and rendering that attempt: a frame before every step and one after the last.

    With ``stored`` (that demonstration as loaded), the replay's block observations must equal
    it, else RuntimeError (the collecting code changed since the file was made)."""
    from osil.stacking.data.dataset import Labelling, collection_shards
    from osil.stacking.world.demonstrator import ScriptedPolicy, run_episode
    from osil.stacking.world.task import load

    dcfg = load_config("stacking_data", cfg.data_scale)
    layout = str(layout_of(task))
    starts: list[tuple[int, dict]] = []
    offset = 0
    for sh in collection_shards(dcfg, split):
        if sh["layout"] == layout:
            starts.append((offset, sh))
            offset += sh["count"]
    found = [(s, sh) for s, sh in starts if s <= index < s + sh["count"]]
    if not found:
        raise ValueError(f"{split} has {offset} demonstrations of {task!r}; no index {index}")
    start, shard = found[0]
    rng = np.random.default_rng(shard["seed"])
    env = load(shard["layout"], seed=rng)
    scripted = ScriptedPolicy.for_env(env, noise_std=shard["noise_std"], rng=rng)
    frames: list[np.ndarray] = []
    shoot = Shooter(env, camera, height, width, label_blocks)
    successes = attempts = 0
    while True:
        if attempts >= shard["max_attempts"]:
            raise RuntimeError(f"the replay of {task!r} demonstration {index} found no success "
                               f"in {attempts} attempts: the world or the demonstrator changed "
                               "since the data were collected; recollect them (notebook 01)")
        attempts += 1
        target = successes == index - start
        labelled = Labelling(scripted)

        def act(obs, rng=None, labelled=labelled, target=target):
            if target and render:
                frames.append(shoot())
            return labelled(obs, rng=rng)

        ep = run_episode(env, act, rng)
        if ep["success"]:
            if target:
                break
            successes += 1
        elif target:
            frames.clear()  # a failed attempt before the stored success
    if render:
        frames.append(shoot())
    if stored is not None and not np.array_equal(ep["observations"][BLOCK_KEY],
                                                 stored.obs[BLOCK_KEY]):
        raise RuntimeError(f"the replay of {task!r} demonstration {index} differs from the "
                           "stored one: the world or the demonstrator changed since the data "
                           "were collected; recollect them (notebook 01)")
    env.close()
    return frames


def _integer_steps(ax):
    """Steps are whole numbers: no 2.5 on the axis of a short episode."""
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))


def _stage_lines(ax, steps, horizontal=False):
    for s in steps:
        (ax.axhline if horizontal else ax.axvline)(s - 0.5, color="white", lw=0.8, ls="--")


# Steps shown after the last change of state when an episode stalls until its time limit (the
# stall itself is one column repeated; the title says how long it lasted).
STALL_MARGIN = 10


# A step moves something when the gripper or a block is this far (m, max per axis: above the
# few millimetres a held block sinks over hundreds of stalled steps, below two of the smallest
# moves of the action grid) from where it was at the last step that moved something: a stalled
# policy may still flip its grip command or its fingers, but the arm and the blocks stay put.
STALL_TOL = 1e-2


def shown_steps(watched: Watched) -> int:
    """How many steps an attention figure shows: all of them, or, when the execution ends in a
    stall (neither the gripper nor a block moved by more than :data:`STALL_TOL` since some step),
    the steps up to that last move and :data:`STALL_MARGIN` more."""
    steps = int(watched.row["steps"])
    obs = watched.observations
    pos = np.concatenate([np.asarray(obs["block_pos"][:steps + 1], np.float64).reshape(
        steps + 1, -1), np.asarray(obs["gripper_pos"][:steps + 1], np.float64)], 1)
    last = 0
    for t in range(1, steps + 1):
        if np.abs(pos[t] - pos[last]).max() > STALL_TOL:
            last = t
    return min(steps, last + STALL_MARGIN)


def _title(watched: Watched, what: str, shown: int) -> str:
    row = watched.row
    steps = int(row["steps"])
    outcome = row["outcome"].replace("_", " ")
    stall = (f"; steps {shown}-{steps} not shown: a stall, nothing moved" if shown < steps
             else "")
    return (f"{what}, {row['layout']}\n{outcome} after {steps} steps, "
            f"{row['stages_completed']} of {layout_of(row['task']).num_stages} stages "
            f"done{stall}")


def plot_block_attention(watched: Watched, axes=None, copy: int = 0):
    """Figures 4(a) and 8: attention over the blocks of the current state (the final
    attention's 2 queries x H heads) at every step, ``copy``'s of the ensemble, with a colour
    bar; dashed lines: the steps at which a stage completed. The title gives the episode's
    outcome; a stall at the end is cut (:func:`shown_steps`)."""
    import matplotlib.pyplot as plt

    w = watched.attention["final"][:, copy]  # (steps, 2, H, N)
    steps, Q, H, N = w.shape
    shown = shown_steps(watched)
    if axes is None:
        _, axes = plt.subplots(Q * H, 1, figsize=(11, 1.3 * Q * H + 0.9), sharex=True,
                               squeeze=False, layout="constrained")
        axes = axes[:, 0]
    letters = [chr(97 + i) for i in range(N)]
    for i, ax in enumerate(axes):
        q, h = divmod(i, H)
        im = ax.imshow(w[:shown, q, h].T, aspect="auto", cmap="viridis", vmin=0, vmax=1,
                       interpolation="nearest")
        ax.set_yticks(range(N), letters, fontsize=9)
        ax.set_ylabel(f"query {q}\nhead {h}", fontsize=9)
        _stage_lines(ax, [e for e in watched.row["stage_ends"] if e <= shown])
    axes[0].figure.colorbar(im, ax=list(axes), label="attention weight", fraction=0.025,
                            pad=0.01)
    axes[-1].set_xlabel("step of the execution (dashed: a stage completed)", fontsize=10)
    _integer_steps(axes[-1])
    axes[0].set_title(_title(watched, "Attention over the current blocks", shown),
                      fontsize=10)
    return axes


def plot_demo_attention(watched: Watched, axes=None, copy: int = 0):
    """Figures 4(b) and 9: attention over the downsampled demonstration at every step, per
    LSTM step and head, ``copy``'s of the ensemble, with a colour bar; y: the embedded frames
    (labelled by their demonstration frame), dashed: the demonstration's stage ends and the
    execution's. The title gives the episode's outcome; a stall at the end is cut
    (:func:`shown_steps`)."""
    import matplotlib.pyplot as plt

    names = sorted((n for n in watched.attention if n.startswith("temporal/")),
                   key=lambda n: int(n.split("/")[1]))
    H = watched.attention[names[0]].shape[2]
    frames = watched.demo_frames[copy]
    real = frames[frames >= 0]
    shown = shown_steps(watched)
    if axes is None:
        _, axes = plt.subplots(len(names) * H, 1, figsize=(11, 1.6 * len(names) * H + 0.9),
                               sharex=True, squeeze=False, layout="constrained")
        axes = axes[:, 0]
    # the embedded frame index at which each demonstration stage ends
    ends = [int(np.searchsorted(real, e, side="right")) for e in watched.demo_stage_ends]
    # one colour scale for every panel (the weights spread over many frames: a fixed [0, 1]
    # would show them all dark)
    top = max(float(watched.attention[n][:shown, copy, :, : len(real)].max()) for n in names)
    for i, ax in enumerate(axes):
        s, h = divmod(i, H)
        w = watched.attention[names[s]][:shown, copy, h, : len(real)]  # (steps, T')
        im = ax.imshow(w.T, aspect="auto", cmap="viridis", vmin=0, vmax=top,
                       interpolation="nearest")
        ticks = (np.arange(len(real)) if len(real) <= 12
                 else np.linspace(0, len(real) - 1, 6).astype(int))
        ax.set_yticks(ticks, [str(real[t]) for t in ticks], fontsize=8)
        ax.set_ylabel(f"LSTM step {s}\nhead {h}", fontsize=9)
        _stage_lines(ax, [e for e in watched.row["stage_ends"] if e <= shown])
        _stage_lines(ax, ends, horizontal=True)
    axes[0].figure.colorbar(im, ax=list(axes), label="attention weight", fraction=0.025,
                            pad=0.01)
    axes[-1].set_xlabel("step of the execution (y: demonstration frame; dashed: stage ends)",
                        fontsize=10)
    _integer_steps(axes[-1])
    axes[0].set_title(_title(watched, f"Attention over the downsampled demonstration "
                             f"({len(real)} of its {watched.demo_length} frames)", shown),
                      fontsize=10)
    return axes


def plot_key_frames(demo: Sequence[tuple[str, np.ndarray]],
                    policy: Sequence[tuple[str, np.ndarray]]):
    """Appendix Figures 10-11: the demonstration's key frames (left) beside the policy's
    (right), one row per stage."""
    import matplotlib.pyplot as plt

    rows = max(len(demo), len(policy))
    fig, axes = plt.subplots(rows, 2, figsize=(6.4, 2.4 * rows), squeeze=False)
    for col, frames in enumerate((demo, policy)):
        for r in range(rows):
            ax = axes[r, col]
            ax.axis("off")
            if r < len(frames):
                title, img = frames[r]
                ax.imshow(img)
                ax.set_title(title, fontsize=8)
    axes[0, 0].text(0.5, 1.25, "demonstration", transform=axes[0, 0].transAxes,
                    ha="center", fontsize=10, weight="bold")
    axes[0, 1].text(0.5, 1.25, "policy, new initial state", transform=axes[0, 1].transAxes,
                    ha="center", fontsize=10, weight="bold")
    fig.tight_layout()
    return fig


def demonstration_key_frames(frames: Sequence[np.ndarray], demo: StoredDemo, layout: str
                             ) -> list[tuple[str, np.ndarray]]:
    """Key frames of a replayed demonstration (:func:`replay_demonstration`): its start and
    the frame at which each stage ended (``stage_ends``)."""
    lay = Layout.parse(layout)
    out = [("start", frames[0])]
    for j, end in enumerate(np.asarray(demo.extras.get("stage_ends", ()), int)):
        src, dst = lay.stages[j]
        out.append((f"stage {j + 1}: {chr(97 + src)} on {chr(97 + dst)} (frame {end})",
                    frames[min(int(end), len(frames) - 1)]))
    return out
