"""Watch a shipped stacking policy try a layout of your choice.

    >>> from osil.stacking import watch
    >>> run = watch.watch("ab cde fg hij", method="dagger", seed=0, out="run.mp4")
    >>> print(run)        # outcome, stages completed, steps, the policies' card
    >>> run.video         # the MP4: the demonstration (left) beside the policy (right)

or from a shell: ``osil watch "ab cde fg hij" --method dagger --out run.mp4``.

What happens, in the evaluation's own terms: the scripted demonstrator (with the data's
injected noise, as every stored demonstration) demonstrates ``layout`` once from one initial
state; the shipped policy of ``method`` (``policies/stacking/<scale>/``) then gets that
demonstration and another initial state of the same layout, and acts greedily with its
ensemble and time limit (both from the policies' card) through
:func:`osil.stacking.reports.watching.watch_episode`, the evaluation's loop. Any layout of 2-10
blocks works, seen in training or not; ``seed`` picks both initial states and the
demonstrator's noise.

The shipped policies are used as they are, whatever the current code's run key (unlike
:func:`osil.stacking.learning.shipped.load_policy`, which serves a notebook's run only its own
policies): the card says which run and commit made them, and :class:`Watched` carries it.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from osil.config import load_config, seed_for
from osil.stacking.methods import METHODS, check_method

# A demonstration that fails is retried from a new initial state (as collection does); the
# noisy demonstrator succeeds on nearly every attempt, so this many failures mean a layout it
# cannot build.
MAX_DEMO_ATTEMPTS = 20


@dataclass
class Watched:
    """One shipped-policy episode on a layout (:func:`watch`)."""

    layout: str
    method: str
    seed: int
    outcome: str  # "success" or the failure class (docs/methods.md, "Outcomes")
    success: bool
    stages: int  # stages of the layout
    stages_completed: int
    steps: int  # control steps the policy took (25 Hz)
    time_limit: int  # the episode's limit in steps
    policies: str  # which shipped policies acted: scale, commit, training iterations
    video: Path | None = None
    seconds: float = 0.0  # wall time of the whole call
    row: dict = field(default_factory=dict, repr=False)  # the evaluation loop's row

    def __str__(self) -> str:
        where = f"; video: {self.video}" if self.video else ""
        return (f"{self.method} on {self.layout!r} (seed {self.seed}): {self.outcome}, "
                f"{self.stages_completed} of {self.stages} stages in {self.steps} of "
                f"{self.time_limit} steps ({self.policies}; {self.seconds:.0f} s){where}")


class PolicyNotShipped(FileNotFoundError):
    """No shipped policy for this method and scale."""


# What a bad layout, method or seed, a missing policy or missing rendering raises: reported to
# the user as a message (command line, widget), not a traceback.
USER_ERRORS = (ValueError, TypeError, PolicyNotShipped, RuntimeError)


def _parse_layout(layout: str):
    from osil.stacking.world.layouts import Layout, LayoutError

    if not isinstance(layout, str):
        raise TypeError(f"layout must be a string such as 'ab cde', got {type(layout).__name__}")
    try:
        return Layout.parse(layout)
    except LayoutError as e:
        raise ValueError(str(e)) from None


def shipped_policy(method: str = "dagger", scale: str = "small"):
    """``(net, card)``: the shipped network of ``method`` for ``scale`` (acting weights, in
    eval mode) and the card of the run that trained it. :class:`PolicyNotShipped` when there
    is none, saying which there are."""
    from osil.stacking.learning import shipped
    from osil.stacking.learning.network import StackingNetConfig, StackingPolicyNet

    check_method(method)
    folder = shipped.shipped_dir(scale)
    card = shipped.card(scale)
    path = folder / f"{method}.pt"
    if card is None or not path.exists():
        have = sorted(p.stem for p in folder.glob("*.pt")) if folder.exists() else []
        raise PolicyNotShipped(
            f"no shipped {method!r} policy for scale {scale!r} in {folder}"
            + (f" (shipped: {', '.join(have)})" if have else " (none is shipped there)")
            + "; run notebooks/03_stacking.ipynb at that scale, which trains and ships them")
    payload = shipped.read_payload(path)
    nc = {k: tuple(v) if isinstance(v, list) else v
          for k, v in payload["meta"]["net_config"].items()}
    net = StackingPolicyNet(StackingNetConfig(**nc))
    net.load_state_dict(payload["state"])
    card = dict(card, iteration=int(payload.get("iteration", 0)))
    return net.eval(), card


def demonstrate(layout: str, seed: int, noise_std: float, frames: tuple[int, int] | None = None):
    """One successful scripted demonstration of ``layout`` (the data's noise; the first success
    from ``seed``'s initial states), as a stored demonstration the policy reads, and, with
    ``frames = (height, width)``, its rendered frames (one before every step and one after the
    last; else an empty list)."""
    from osil.stacking.data.dataset import Labelling, episode_to_demo
    from osil.stacking.reports.watching import Shooter
    from osil.stacking.world.demonstrator import ScriptedPolicy, run_episode
    from osil.stacking.world.task import load

    rng = np.random.default_rng(seed_for(seed, "watch", "demonstration"))
    env = load(layout, seed=rng)
    scripted = ScriptedPolicy.for_env(env, noise_std=noise_std, rng=rng)
    shoot = Shooter(env, "front", *frames, True) if frames else None
    try:
        for _ in range(MAX_DEMO_ATTEMPTS):
            shots: list[np.ndarray] = []
            labelled = Labelling(scripted)

            def act(obs, rng=None, labelled=labelled, shots=shots):
                if shoot is not None:
                    shots.append(shoot())
                return labelled(obs, rng=rng)

            ep = run_episode(env, act, rng)
            if ep["success"]:
                if shoot is not None:
                    shots.append(shoot())
                return episode_to_demo(ep, {"source": "watch", "seed": int(seed)},
                                       clean=labelled.labels), shots
    finally:
        env.close()
    raise RuntimeError(f"the scripted demonstrator failed {MAX_DEMO_ATTEMPTS} times on "
                       f"{layout!r} (seed {seed}): try another seed")


def watch(layout: str, method: str = "dagger", seed: int = 0, *, scale: str = "small",
          out: str | Path | None = None, height: int = 180, fps: int = 25,
          video: bool = True) -> Watched:
    """The shipped ``method`` policy on ``layout`` from a new initial state, conditioned on a
    fresh demonstration (module docstring); with ``video``, an MP4 of the demonstration beside
    the policy at ``out`` (default ``watch_<layout>_<method>_<seed>.mp4`` in the working
    folder), ``height`` pixels high per half, ``fps`` frames per second (25: real time)."""
    from osil.stacking.data.dataset import layout_of
    from osil.stacking.learning import evaluation
    from osil.stacking.learning.policy import policy_view
    from osil.stacking.reports import watching
    from osil.stacking.world import render

    t0 = time.perf_counter()
    lay = _parse_layout(layout)
    if lay.num_blocks < 2:
        raise ValueError(f"layout {layout!r} has no stacking to watch")
    net, card = shipped_policy(method, scale)
    cfg = card["config"]
    data_cfg = load_config("stacking_data", cfg["data_scale"])
    if video and not render.gl_available():
        raise RuntimeError(f"cannot render the video: {render.gl_unavailable_reason()} "
                           "(or pass video=False / --no-video for the outcome alone)")
    width = height * 4 // 3
    task = str(lay).replace(" ", "_")
    stored, demo_frames = demonstrate(str(lay), seed, data_cfg.noise_std,
                                      (height, width) if video else None)
    demo = policy_view({task: [stored]})[task][0]
    (episode,) = evaluation.make_episodes({task: [demo]}, 1, seed_for(seed, "watch", "episode"),
                                          steps_per_stage=cfg.get("eval_steps_per_stage"))
    spec = evaluation.NetSpec.from_net(net, int(cfg["ensemble"]),
                                       seed_for(seed, "watch", "ensemble"))
    w = watching.watch_episode(spec, episode, render=video, height=height, width=width)
    path = None
    if video:
        outcome = w.row["outcome"]
        frames = render.side_by_side(demo_frames, w.frames, titles=(
            f"demonstration: {lay}", f"{method} policy: {outcome}"))
        path = Path(out or f"watch_{task}_{method}_{seed}.mp4")
        path.parent.mkdir(parents=True, exist_ok=True)
        path = Path(render.video(frames, path, fps=fps))  # a GIF without an MP4 plugin
    row = w.row
    return Watched(
        layout=str(lay), method=method, seed=int(seed), outcome=row["outcome"],
        success=bool(row["success"]), stages=layout_of(task).num_stages,
        stages_completed=int(row["stages_completed"]), steps=int(row["steps"]),
        time_limit=int(episode["steps_per_stage"]) * layout_of(task).num_stages,
        policies=(f"shipped {card['scale']} policies of commit {card['commit']}, "
                  f"{card['iteration']} iterations in their last round"),
        video=path, seconds=time.perf_counter() - t0, row=row)


def widget(layout: str = "ab cde fg hij", method: str = "dagger", seed: int = 0, *,
           scale: str = "small", height: int = 180):
    """A JupyterLab widget: a layout box, a policy menu, a seed box and a *Watch* button; a
    click runs :func:`watch` and shows the video (embedded in the notebook) and the outcome
    below, or the error that stopped it. Needs ``ipywidgets`` (the ``notebooks`` extra)."""
    import tempfile

    import ipywidgets as widgets
    from IPython.display import Image, Video, display

    from osil.stacking.learning import shipped

    card = shipped.card(scale)
    if card is None:
        raise PolicyNotShipped(f"no policies are shipped for scale {scale!r} "
                               f"({shipped.shipped_dir(scale)}): nothing to watch")
    layout_box = widgets.Text(value=layout, description="layout",
                              placeholder="towers top block first, e.g. ab cde")
    methods = sorted(card["methods"], key=lambda m: (m != "dagger", m))
    method_box = widgets.Dropdown(options=methods, value=method if method in methods
                                  else methods[0], description="policy")
    seed_box = widgets.IntText(value=seed, description="seed")
    button = widgets.Button(description="Watch", button_style="primary",
                            tooltip="run the shipped policy on this layout (about a minute)")
    shown = widgets.Output()
    folder = Path(tempfile.mkdtemp(prefix="osil_watch_"))

    def on_click(_):
        shown.clear_output()
        button.disabled = True
        with shown:
            print(f"{method_box.value} on {layout_box.value!r}, seed {seed_box.value}: running ...")
            try:
                result = watch(layout_box.value, method_box.value, int(seed_box.value),
                               scale=scale, height=height,
                               out=folder / f"watch_{len(list(folder.iterdir()))}.mp4")
            except USER_ERRORS as e:
                shown.clear_output()
                print(f"error: {e}")
                return
            finally:
                button.disabled = False
            shown.clear_output()
            if result.video.suffix == ".gif":  # no MP4 plugin (render.video's fallback)
                display(Image(filename=str(result.video)))
            else:
                display(Video(str(result.video), embed=True, html_attributes="controls autoplay"))
            print(result)

    button.on_click(on_click)
    box = widgets.VBox([widgets.HBox([layout_box, method_box, seed_box, button]), shown])
    box.button, box.output = button, shown  # for a script or a test to click and read
    box.layout_box, box.method_box, box.seed_box = layout_box, method_box, seed_box
    return box


def main(argv=None) -> int:
    """``osil watch LAYOUT [--method M] [--seed S] [--out run.mp4]``."""
    ap = argparse.ArgumentParser(
        prog="osil watch",
        description="Watch a shipped block-stacking policy try a layout: it gets one fresh "
        "demonstration of the layout, then acts from a new initial state; writes an MP4 of "
        "the demonstration beside the policy and prints the outcome.")
    ap.add_argument("layout", help="towers top block first, separated by spaces, e.g. "
                    "'ab cde fg hij' (2-10 blocks a, b, c, ...)")
    ap.add_argument("--method", default="dagger", choices=sorted(METHODS),
                    help="which shipped policy acts (default: dagger)")
    ap.add_argument("--seed", type=int, default=0, help="initial states and noise (default 0)")
    ap.add_argument("--scale", default="small", help="which shipped policies (default small)")
    ap.add_argument("--out", default=None, help="the MP4 to write (default "
                    "watch_<layout>_<method>_<seed>.mp4)")
    ap.add_argument("--height", type=int, default=180, help="pixels per half (default 180)")
    ap.add_argument("--no-video", action="store_true", help="the outcome only, no rendering")
    args = ap.parse_args(argv)
    try:
        result = watch(args.layout, args.method, args.seed, scale=args.scale, out=args.out,
                       height=args.height, video=not args.no_video)
    except USER_ERRORS as e:
        print(f"osil watch: error: {e}", file=sys.stderr)
        return 2
    print(result)
    return 0


__all__ = ["MAX_DEMO_ATTEMPTS", "PolicyNotShipped", "USER_ERRORS", "Watched", "demonstrate", "main",
           "shipped_policy", "watch", "widget"]
