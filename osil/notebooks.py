"""What the numbered notebooks share beyond the library: a guard on their parameters.

papermill passes ``-p NAME VALUE`` as a cell of assignments after the notebook's ``parameters``
cell and only warns about a name that cell does not define, so a misspelled parameter
(``-p eval_episode 3``) would run the preset as if nothing was asked. A notebook's imports cell
ends with ``guard = ParameterGuard(globals(), "<notebook>.ipynb")``; the cell after its
parameters starts with ``guard.check(globals())``, which refuses every name that appeared in
between and is not one of the parameters cell's.
"""

from __future__ import annotations

import ast
import difflib
import json
from collections.abc import Mapping
from functools import lru_cache

from osil.io import repo_root


@lru_cache(maxsize=None)
def notebook_parameters(notebook: str) -> frozenset[str]:
    """The names the ``parameters`` cell of ``notebooks/<notebook>`` assigns."""
    path = repo_root() / "notebooks" / notebook
    cells = [c for c in json.loads(path.read_text())["cells"]
             if "parameters" in c.get("metadata", {}).get("tags", [])]
    if len(cells) != 1:
        raise ValueError(f"{path} has {len(cells)} cells tagged 'parameters', not one")
    source = cells[0]["source"]
    tree = ast.parse(source if isinstance(source, str) else "".join(source))
    names = set()
    for node in tree.body:
        targets = node.targets if isinstance(node, ast.Assign) else \
            [node.target] if isinstance(node, ast.AnnAssign) else []
        names |= {t.id for t in targets if isinstance(t, ast.Name)}
    return frozenset(names)


class ParameterGuard:
    """Remembers the names a notebook defined before its parameters (``namespace``: the
    notebook's ``globals()``); :meth:`check` refuses any name defined since that is not a
    parameter of ``notebook``."""

    def __init__(self, namespace: Mapping[str, object], notebook: str):
        self.notebook = notebook
        self.before = set(namespace)
        notebook_parameters(notebook)  # a notebook without one parameters cell fails here

    def check(self, namespace: Mapping[str, object]) -> None:
        known = notebook_parameters(self.notebook)
        new = {n for n, v in namespace.items() if n not in self.before and v is not self
               and not n.startswith("_")}  # IPython's own history names start with _
        unknown = sorted(new - known)
        if not unknown:
            return
        hints = []
        for name in unknown:
            near = difflib.get_close_matches(name, sorted(known), n=1)
            hints.append(f"{name!r}" + (f" (did you mean {near[0]!r}?)" if near else ""))
        raise ValueError(
            f"{self.notebook} has no parameter {', '.join(hints)}: its parameters are "
            f"{', '.join(sorted(known))}. Pass one with papermill's -p NAME VALUE (a list "
            "with -y \"NAME: [...]\").")
