"""Trained stacking policies that ship with the repository, so that a fresh clone can watch
and study them in minutes instead of training for hours.

Layout (``policies/stacking/<scale>/``, committed):

* ``<method>.pt``: the acting weights of ``method``'s final policy (its weight average when the
  run kept one) with the checkpoint metadata and the run key, in the checked file format
  (:func:`osil.io.atomic_write_checked`: a damaged file is refused, not read);
* ``evaluations.csv.gz``: the main evaluation, one row per (method, episode) incl. the Demo
  policy, what Figure 6 and the claims table read;
* ``card.json`` and ``README.md``: the card: the config, the run key (data key and code
  version), the commit, and per method its iterations, training time and evaluation summary.

A shipped policy is used only for the run it came from: :func:`load_policy` takes the cache's
checkpoint first, then the shipped one if the shipped run key equals the run's key
(:attr:`.runs.Run.key`: the
training fields, the data's key and the learning code's version), and otherwise says what
differs and returns None, so the caller trains. Writing them is :func:`ship`'s job, after a
run of notebook 03.
"""

from __future__ import annotations

import io
import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import pandas as pd
import torch

from osil.config import SCALES, config_dict
from osil.io import (
    CorruptFileError,
    atomic_write_bytes,
    atomic_write_checked,
    atomic_write_text,
    read_checked,
    repo_root,
)
from osil.stacking.config import StackingConfig
from osil.stacking.data import splits
from osil.stacking.learning import experiment, training
from osil.stacking.learning.network import StackingPolicyNet
from osil.stacking.learning.runs import Run
from osil.stacking.methods import check_method
from osil.train import load_checkpoint

# Evaluation columns kept in the shipped file (everything a table or figure reads, and the time
# limit each episode ran under).
EVAL_COLUMNS = ("method", "task", "layout", "split", "stages", "blocks", "episode", "demo_slot",
                "seed", "start_stage", "outcome", "success", "steps", "steps_per_stage",
                "stages_completed")


# A shipped file is committed, not rebuilt: a damaged one comes back from git.
_RESTORE = "restore the shipped files with `git checkout -- policies/` (they are not rebuilt)"


def shipped_dir(scale: str) -> Path:
    """``policies/stacking/<scale>/``; ``ValueError`` for a scale that is not one of
    ``osil.config.SCALES``."""
    if scale not in SCALES:
        raise ValueError(f"unknown scale {scale!r}: choose one of {', '.join(SCALES)}")
    return repo_root() / "policies" / "stacking" / scale


def read_shipped(path: Path) -> bytes:
    """The bytes of a shipped checked file; a damaged one is refused with how to restore it."""
    try:
        return read_checked(path)
    except CorruptFileError as exc:
        raise CorruptFileError(path, exc.reason, _RESTORE) from None


def read_payload(path: Path) -> dict:
    """The checked contents of a shipped ``<method>.pt`` (``meta``, ``run_key``, ``state``,
    ``iteration``); a damaged file is refused (:func:`read_shipped`)."""
    return torch.load(io.BytesIO(read_shipped(path)), map_location="cpu", weights_only=False)


def key_differences(a: Mapping, b: Mapping, prefix: str = "") -> list[str]:
    """The keys (dotted) where two nested dicts differ."""
    out = []
    for k in sorted(set(a) | set(b), key=str):
        x, y = a.get(k), b.get(k)
        if isinstance(x, Mapping) and isinstance(y, Mapping):
            out += key_differences(x, y, f"{prefix}{k}.")
        elif x != y:
            out.append(f"{prefix}{k}")
    return out


def card(scale: str) -> dict | None:
    """The card of the policies shipped for ``scale`` (None if none are)."""
    path = shipped_dir(scale) / "card.json"
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CorruptFileError(path, f"is not a readable card ({exc})", _RESTORE) from None


def policies_id(cfg: StackingConfig | Run) -> str:
    """The id of the policies a run trains (the hash of its run key, the name of its cache
    folder, ``run`` in the card it ships): what every figure of notebooks 03 and 04 records as
    ``policies`` in ``figures/manifest.json``."""
    return Run.of(cfg).dir.name


def why_not_shipped(cfg: StackingConfig | Run, scale: str) -> str | None:
    """None if the policies shipped for ``scale`` were trained by exactly ``cfg``'s run (same
    run key), else why not."""
    run = Run.of(cfg)
    cfg = run.cfg
    c = card(scale)
    if c is None:
        return f"no policies are shipped for {scale!r} ({shipped_dir(scale)})"
    want = json.loads(json.dumps(run.key))
    diff = key_differences(c["run_key"], want)
    if diff:
        why = (f"the policies shipped for {scale!r} were trained by another run: it differs "
               f"in {', '.join(diff[:8])}{' ...' if len(diff) > 8 else ''} (a config field, "
               "the data or the learning code changed since they were shipped)")
        if "scoring" in diff:
            why += (f"; the attention scoring here is {want['scoring']!r}, theirs "
                    f"{c['run_key'].get('scoring', 'torch')!r} (docs/install.md, the attention "
                    "kernel)")
        return why
    return None


def load_policy(cfg: StackingConfig | Run, method: str, scale: str | None = None,
                verbose: bool = True) -> StackingPolicyNet | None:
    """``method``'s final policy for ``cfg``: the cache's checkpoint if it is complete, else
    the shipped one for ``scale`` (default ``cfg.data_scale``) if it was trained by ``cfg``'s
    run; None (and, with ``verbose``, why) when neither exists, so the caller trains."""
    check_method(method)
    if scale is not None:
        shipped_dir(scale)  # checks the name
    run = Run.of(cfg)
    cfg = run.cfg
    r = run.rounds_of(method)
    if training.checkpoint_complete(run, method, r):
        return training.load_policy(run, method)
    scale = scale or cfg.data_scale
    why = why_not_shipped(run, scale)
    path = shipped_dir(scale) / f"{method}.pt"
    if why is None and not path.exists():
        why = f"no shipped policy for {method!r} in {shipped_dir(scale)}"
    if why is not None:
        if verbose:
            print(f"{method}: not in the cache, and {why}")
        return None
    payload = read_payload(path)
    meta = run.model_meta(method, r)
    if payload.get("meta") != meta:
        raise ValueError(f"{path} holds a policy for {payload.get('meta')}, not {meta}: the "
                         "shipped files are inconsistent; ship them again")
    if payload.get("run_key") != json.loads(json.dumps(run.key)):
        raise ValueError(f"{path} was trained by another run than its card says: ship again")
    net = StackingPolicyNet(run.net_config(method))
    net.load_state_dict(payload["state"])
    return net.eval()


def load_evaluations(cfg: StackingConfig | Run, scale: str | None = None) -> pd.DataFrame | None:
    """The shipped main evaluation of ``cfg``'s run (one row per method and episode), or None
    if none was shipped for that run."""
    run = Run.of(cfg)
    scale = scale or run.cfg.data_scale
    if why_not_shipped(run, scale) is not None:
        return None
    path = shipped_dir(scale) / "evaluations.csv.gz"
    if not path.exists():
        return None
    try:
        return pd.read_csv(path)
    except (OSError, EOFError, ValueError, pd.errors.ParserError) as exc:
        raise CorruptFileError(path, f"cannot be read ({type(exc).__name__}: {exc})",
                               _RESTORE) from None


def main_evaluations(cfg: StackingConfig | Run, data: splits.StackingData,
                     methods: Sequence[str] | None = None, scale: str | None = None
                     ) -> pd.DataFrame | None:
    """The main evaluation of ``cfg``'s run (``methods``, default ``cfg.methods``, and the Demo
    policy): from the cache where every one is cached, else the shipped file of that run, else
    None (run notebook 03)."""
    run = Run.of(cfg)
    cfg = run.cfg
    from osil.io import load_pickle
    from osil.stacking.learning import evaluation
    from osil.stacking.learning.experiment import policy_spec

    methods = list(methods or cfg.methods)
    episodes = experiment.eval_episodes(run, data)
    parts = []
    for m in methods:
        net = load_policy(run, m, scale, verbose=False)
        path = None if net is None else run.evaluation_path(m, policy_spec(run, m, net),
                                                           episodes)
        if path is None or not path.exists():
            parts = None
            break
        parts.append(load_pickle(path))
    demo = run.evaluation_path("demo", evaluation.ScriptedSpec(data.data_config.noise_std),
                               episodes)
    if parts is not None and demo.exists():
        ev = pd.concat([*parts, load_pickle(demo)], ignore_index=True)
        return ev[[c for c in EVAL_COLUMNS if c in ev.columns]]
    shipped = load_evaluations(run, scale)
    if shipped is None:
        return None
    keep = shipped["method"].isin([*methods, "demo"])
    return shipped[keep].reset_index(drop=True)


def ship(cfg: StackingConfig | Run, results: experiment.Results, scale: str, commit: str,
         methods: Sequence[str] | None = None) -> Path:
    """Write the final policies of ``results`` (a cached run of ``cfg``) and its evaluation
    into :func:`shipped_dir` ``(scale)``, with their card; returns the folder."""
    run = Run.of(cfg)
    cfg = run.cfg
    out = shipped_dir(scale)
    out.mkdir(parents=True, exist_ok=True)
    key = json.loads(json.dumps(run.key))
    methods = list(methods or results.trained)
    ev = results.evaluations
    summary = {}
    for m in methods:
        r = run.rounds_of(m)
        payload = load_checkpoint(run.checkpoint_path(m, r), run.model_meta(m, r))
        state = payload.get("ema") if cfg.ema_decay and payload.get("ema") is not None \
            else payload["model"]
        buf = io.BytesIO()
        torch.save({"meta": run.model_meta(m, r), "run_key": key,
                    "state": {k: v.detach().cpu().clone() for k, v in state.items()},
                    "iteration": int(payload.get("iteration", 0))}, buf)
        atomic_write_checked(out / f"{m}.pt", buf.getbuffer())
        tr = results.trained.get(m)
        rows = ev[ev["method"] == m]
        summary[m] = {
            "round": r, "iterations": int(tr.history["iteration"].max()) if tr else None,
            "train_minutes": round(tr.train_seconds / 60, 1) if tr else None,
            "episodes": int(len(rows)),
            "success": round(float(rows["success"].mean()), 4) if len(rows) else None,
        }
    cols = [c for c in EVAL_COLUMNS if c in ev.columns]
    buf = io.BytesIO()
    ev[cols].to_csv(buf, index=False, compression={"method": "gzip", "mtime": 0})
    atomic_write_bytes(out / "evaluations.csv.gz", buf.getvalue())
    info = {"scale": scale, "commit": commit, "config": config_dict(cfg), "run_key": key,
            "run": policies_id(run), "methods": summary}
    atomic_write_text(out / "card.json", json.dumps(info, indent=2, sort_keys=True) + "\n")
    atomic_write_text(out / "README.md", _card_markdown(info, ev))
    return out


def _card_markdown(info: dict, ev: pd.DataFrame) -> str:
    from osil.stacking.learning.evaluation import success_table

    lines = [f"# Shipped block-stacking policies, `{info['scale']}`", "",
             f"Trained by notebook 03 at commit `{info['commit']}`; loaded by "
             "`osil.stacking.learning.shipped.load_policy` only for a run with the same key "
             "(`card.json`: config, data key, learning-code version).", "",
             "| method | round | iterations | training (min) | episodes | success |",
             "|---|---|---|---|---|---|"]
    for m, s in info["methods"].items():
        succ = "" if s["success"] is None else f"{100 * s['success']:.1f}%"
        lines.append(f"| {m} | {s['round']} | {s['iterations']} | {s['train_minutes']} | "
                     f"{s['episodes']} | {succ} |")
    lines += ["", "Success by split and number of stages (95% Wilson interval, episodes):", ""]
    t = success_table(ev, by=("method", "split", "stages"))
    lines.append("| method | split | stages | success | interval | episodes |")
    lines.append("|---|---|---|---|---|---|")
    for (m, split, st), row in t.iterrows():
        lines.append(f"| {m} | {split} | {st} | {100 * row['success']:.1f}% | "
                     f"[{100 * row['ci_low']:.1f}, {100 * row['ci_high']:.1f}] | "
                     f"{int(row['episodes'])} |")
    return "\n".join(lines) + "\n"


__all__ = ["EVAL_COLUMNS", "card", "load_evaluations", "load_policy", "main_evaluations",
           "ship", "shipped_dir", "why_not_shipped"]
