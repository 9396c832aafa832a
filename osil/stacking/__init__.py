"""Block stacking with a Fetch arm (paper section 3.2) as a dm_control composer task.

The package's wings, lowest first (each imports only those below it; docs/architecture.md):
``world`` (the environment, the scripted demonstrator, rendering), ``config`` and ``methods``,
``data``, ``learning``, ``reports``.

The world's public API (re-exported lazily, so ``import osil.stacking.world.layouts`` stays
light):

* ``load(layout, *, seed, start_stage=0, **options) -> StackingEnvironment`` (a
  ``composer.Environment`` / ``dm_env.Environment``), ``StackingTask``,
  ``STEPS_PER_STAGE``, ``MAX_DELTA`` (``osil.stacking.world.task``);
* ``ScriptedPolicy``, ``DemoParams``, ``DEFAULT_NOISE_STD``, ``run_episode``
  (``osil.stacking.world.demonstrator``);
* ``discretise``, ``undiscretise``, ``bin_centres`` (``osil.stacking.world.actions``);
* ``frame``, ``video`` (``osil.stacking.world.render``);
* ``Layout``, ``LayoutError``, ``MAX_BLOCKS`` (``osil.stacking.world.layouts``), ``Outcome``,
  ``Geometry`` (``osil.stacking.world.outcomes``).
"""

import importlib as _importlib
import os as _os

# Headless rendering by default (set MUJOCO_GL before dm_control is imported to override).
_os.environ.setdefault("MUJOCO_GL", "egl")

_EXPORTS = {
    "load": "task",
    "StackingTask": "task",
    "StackingEnvironment": "task",
    "STEPS_PER_STAGE": "task",
    "MAX_DELTA": "task",
    "ScriptedPolicy": "demonstrator",
    "DemoParams": "demonstrator",
    "DEFAULT_NOISE_STD": "demonstrator",
    "run_episode": "demonstrator",
    "discretise": "actions",
    "undiscretise": "actions",
    "bin_centres": "actions",
    "frame": "render",
    "video": "render",
    "Layout": "layouts",
    "LayoutError": "layouts",
    "MAX_BLOCKS": "layouts",
    "Outcome": "outcomes",
    "Geometry": "outcomes",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(_importlib.import_module(f"{__name__}.world.{module}"), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
