"""The block stacking methods (paper section 5) by name: what each one conditions on, whether it
runs DAgger rounds, a head it pins, and the names the tables and figures print.

Kept apart from :mod:`osil.stacking.learning` (which imports torch) so that
:class:`osil.stacking.config.StackingConfig` can check its ``methods`` without that import.
``"demo"``, in :data:`PRETTY` and in result rows only, is the scripted demonstrator evaluated as
a policy (the paper's Demo column; :func:`osil.stacking.learning.experiment.evaluate_scripted`),
not a learned method.
"""

METHODS = {
    "bc": {"conditioning": "full", "dagger": False},
    "dagger": {"conditioning": "full", "dagger": True},
    "snapshot": {"conditioning": "snapshot", "dagger": True},
    "final_state": {"conditioning": "final_state", "dagger": True},
    "bc_discrete": {"conditioning": "full", "dagger": False, "action_head": "discrete"},
    "dagger_discrete": {"conditioning": "full", "dagger": True, "action_head": "discrete"},
    "bc_continuous": {"conditioning": "full", "dagger": False, "action_head": "continuous"},
    "dagger_continuous": {"conditioning": "full", "dagger": True, "action_head": "continuous"},
    "snapshot_bc": {"conditioning": "snapshot", "dagger": False},
    "final_state_bc": {"conditioning": "final_state", "dagger": False},
}
PRETTY = {"demo": "Demo", "bc": "BC", "dagger": "DAGGER", "snapshot": "Snapshot",
          "final_state": "Final state", "bc_discrete": "BC (CE head)",
          "dagger_discrete": "DAGGER (CE head)", "bc_continuous": "BC (l2 head)",
          "dagger_continuous": "DAGGER (l2 head)",
          "snapshot_bc": "Snapshot (BC)", "final_state_bc": "Final state (BC)"}


def check_method(method: object) -> str:
    """``method`` if it names a method, else ``ValueError`` listing the methods (and the
    nearest one, for a misspelling)."""
    if isinstance(method, str) and method in METHODS:
        return method
    import difflib

    near = difflib.get_close_matches(str(method), list(METHODS), n=1)
    hint = f" (did you mean {near[0]!r}?)" if near else ""
    raise ValueError(f"unknown method {method!r}{hint}: choose one of {', '.join(METHODS)}")
