"""The ``osil`` command line (``[project.scripts]``): one subcommand per task.

    osil watch "ab cde fg hij" --method dagger --out run.mp4
    osil run-state pack --scale small
"""

from __future__ import annotations

import sys

COMMANDS = {
    "watch": "watch a shipped block-stacking policy try a layout (osil.stacking.watch)",
    "run-state": "carry a stacking run in progress between machines through the repository "
                 "(osil.stacking.learning.run_state)",
}


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        lines = "\n".join(f"  {name:10s}{what}" for name, what in COMMANDS.items())
        print(f"usage: osil COMMAND [options]\n\ncommands:\n{lines}\n\n"
              "osil COMMAND --help says more.", file=sys.stderr if argv else sys.stdout)
        if argv and argv[0] not in ("-h", "--help"):
            print(f"osil: error: unknown command {argv[0]!r}", file=sys.stderr)
            return 2
        return 0
    if argv[0] == "watch":
        from osil.stacking.watch import main as watch_main

        return watch_main(argv[1:])
    if argv[0] == "run-state":
        from osil.stacking.learning.run_state import main as run_state_main

        return run_state_main(argv[1:])
    return 2  # unreachable: every command is dispatched above


if __name__ == "__main__":
    sys.exit(main())
