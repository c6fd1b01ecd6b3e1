"""``python -m ptsf_torch``: the list of commands; ``python -m ptsf_torch <command> [args]`` runs one.

Each command is also a console script (``ptsf-train``, ...) and a module
(``python -m ptsf_torch.train``); all three spellings take the same arguments. The command's
module (and with it Hydra) is imported only when that command runs, so the listing stays cheap.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Sequence

from ptsf_torch._version import __version__

__all__ = ["COMMANDS", "main"]

#: command -> (console script, module, Hydra app?, one-line description)
COMMANDS: dict[str, tuple[str, str, bool, str]] = {
    "train": (
        "ptsf-train",
        "ptsf_torch.train",
        True,
        "run an experiment or a sweep (Hydra app)",
    ),
    "report": (
        "ptsf-report",
        "ptsf_torch.report",
        False,
        "aggregate a sweep folder into report.csv/.md and plots",
    ),
    "bench": (
        "ptsf-bench",
        "ptsf_torch.bench",
        True,
        "time the building blocks (Hydra app)",
    ),
    "feasibility": (
        "ptsf-feasibility",
        "ptsf_torch.feasibility",
        True,
        "map where the tightened QPs are feasible (Hydra app)",
    ),
    "collect": (
        "ptsf-collect",
        "ptsf_torch.collect",
        True,
        "write excitation logs from an experiment's MuJoCo plant (Hydra app)",
    ),
}


def usage() -> str:
    """The command list printed by ``python -m ptsf_torch``."""
    width = max(map(len, COMMANDS))
    script_width = max(len(c[0]) for c in COMMANDS.values())
    lines = [
        "usage: python -m ptsf_torch <command> [args ...]",
        "",
        f"ptsf_torch {__version__}: learning-based prescribed-time safety filters",
        "",
        "commands (and their console scripts):",
    ]
    for name, (script, _, _, text) in COMMANDS.items():
        lines.append(f"  {name:<{width}}  {script:<{script_width}}  {text}")
    lines += [
        "",
        "python -m ptsf_torch <command> --help shows the options of a command; each command also",
        "runs as its console script or as python -m ptsf_torch.<command>.",
    ]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Print the commands (no argument, ``-h``, ``--help``), the version (``--version``), or run
    ``argv[0]`` with the remaining arguments and return its exit status."""
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help"):
        print(usage())
        return 0
    if args[0] == "--version":
        print(f"ptsf_torch {__version__}")
        return 0
    name, rest = args[0], args[1:]
    if name not in COMMANDS:
        print(usage(), file=sys.stderr)
        print(
            f"\npython -m ptsf_torch: unknown command {name!r} "
            f"(expected one of {', '.join(COMMANDS)})",
            file=sys.stderr,
        )
        return 2
    _, module_name, hydra_app, _ = COMMANDS[name]
    module = importlib.import_module(module_name)
    if not hydra_app:
        return int(module.main(rest) or 0)
    # A Hydra app parses sys.argv itself: make it look like ``python -m <module> <rest>``.
    sys.argv = [module.__file__ or module_name, *rest]
    module.main()
    return 0


if __name__ == "__main__":
    sys.exit(main())
