"""mkdocs hook: the configuration reference (reference/config.md) generated from conf/ at build
time, so that it cannot go stale: every config file verbatim, then every callable a ``_target_``
of conf/ names with its parameters (``inspect.signature``) and the first paragraph of its
docstring. ``render()`` is also what tests/test_docs_site.py checks."""

from __future__ import annotations

import inspect
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "conf"
PAGE = "reference/config.md"

INTRO = """# Configuration reference

Generated from the packaged config files (`conf/`) when the site is built: every key with the
comment that documents it, exactly as in the file. `config.yaml` is the schema: a key that no
packaged file defines is refused with the closest known key (`ptsf_torch.app.config`). Override
any key on the command line (`runs=10 safety.alpha=100`), select a file of a group with
`group=name` (`kernel=matern52`) and an experiment with `+experiment=name`;
`python -m ptsf_torch.train --cfg job` prints the composed config.

The last section, *Callables named by `_target_`*, lists for each `_target_` of these files the
parameters its node takes (a node's keys besides `_target_` and `_partial_` are its keyword
arguments). A required parameter that no packaged file sets is passed by ptsf_torch when it
builds the part: `dtype` and `device` (robot, uncertainty, reference, nominal law, barrier,
`gp.mean.function`), the `robot` (barrier), the `reference` and the order `order` (nominal law),
the data and the `gp` options (kernel).
"""

TARGETS_INTRO = """## Callables named by `_target_`

Every `_target_` of the files above, with the signature of the callable (for a class: its
constructor), the first paragraph of its docstring, the files that name it and the parameters
they set. Write a new node with these keys, e.g. `robot: {_target_: ..., urdf: my_arm.urdf}`.
"""


def _fence(path: Path) -> str:
    return f"```yaml\n{path.read_text().rstrip()}\n```\n"


def render() -> str:
    """The page: conf/config.yaml, then each config group's files, then the other top-level
    files (bench.yaml)."""
    parts = [INTRO, "## config.yaml (the defaults and the schema)\n", _fence(CONF / "config.yaml")]
    for group in sorted(p for p in CONF.iterdir() if p.is_dir()):
        files = sorted(group.rglob("*.yaml"))
        if not files:
            continue
        parts.append(f"## {group.name}/\n")
        for path in files:
            rel = path.relative_to(group).with_suffix("")
            parts.append(f"### {group.name}={rel.as_posix()}\n\n{_fence(path)}")
    for path in sorted(CONF.glob("*.yaml")):
        if path.name != "config.yaml":
            parts.append(f"## {path.name}\n\n{_fence(path)}")
    parts.append(TARGETS_INTRO)
    parts += [_target_section(t, uses) for t, uses in sorted(targets().items())]
    return "\n".join(parts)


# --- the callables behind _target_ ------------------------------------------------------------
def _label(path: Path) -> str:
    """``group=name`` for a group's file, the file name for a top-level one."""
    parts = path.relative_to(CONF).with_suffix("").parts
    if len(parts) == 1:
        return path.name
    group = 2 if parts[0] == "hydra" else 1  # hydra/help, hydra/callbacks: Hydra's own groups
    return f"{'/'.join(parts[:group])}={'/'.join(parts[group:])}"


def _nodes(tree):
    """Every mapping with a ``_target_`` in a parsed yaml tree."""
    if isinstance(tree, dict):
        if isinstance(tree.get("_target_"), str):
            yield tree
        for value in tree.values():
            yield from _nodes(value)
    elif isinstance(tree, list):
        for value in tree:
            yield from _nodes(value)


def targets() -> dict[str, dict[str, set[str]]]:
    """``_target_`` -> {file label -> the keys its nodes set there} over every file of conf/."""
    out: dict[str, dict[str, set[str]]] = {}
    for path in sorted(CONF.rglob("*.yaml")):
        for node in _nodes(yaml.safe_load(path.read_text())):
            keys = {k for k in node if not str(k).startswith("_")}
            out.setdefault(node["_target_"], {}).setdefault(_label(path), set()).update(keys)
    return out


def _annotation(param: inspect.Parameter) -> str:
    if param.annotation is inspect.Parameter.empty:
        return ""
    text = (
        param.annotation
        if isinstance(param.annotation, str)
        else inspect.formatannotation(param.annotation)
    )
    return f" (`{text}`)"


def _param_line(param: inspect.Parameter, set_keys: set[str]) -> str:
    stars = {param.VAR_POSITIONAL: "*", param.VAR_KEYWORD: "**"}.get(param.kind, "")
    if stars:
        return f"- `{stars}{param.name}`{_annotation(param)}"
    default = (
        "**required**"
        if param.default is inspect.Parameter.empty
        else f"default `{param.default!r}`"
    )
    where = "; set in conf/" if param.name in set_keys else ""
    return f"- `{param.name}`{_annotation(param)}: {default}{where}"


def _summary(obj) -> str:
    doc = inspect.getdoc(obj) or ""
    if not doc and inspect.isclass(obj):
        doc = inspect.getdoc(obj.__init__) or ""
    return " ".join(doc.split("\n\n")[0].split()) or "(no docstring)"


def _target_section(target: str, uses: dict[str, set[str]]) -> str:
    """One callable: its summary, the files naming it and one line per parameter."""
    from hydra.utils import get_object

    files = ", ".join(f"`{label}`" for label in sorted(uses))
    head = f"### {target}\n"
    try:
        obj = get_object(target)
        signature = inspect.signature(obj)
    except Exception as err:  # the page says so; tests/test_docs_site.py requires none
        why = f"{type(err).__name__}: {err}"
        return f"{head}\nUsed in {files}. Not importable where the site was built ({why}).\n"
    set_keys = set().union(*uses.values())
    lines = [_param_line(p, set_keys) for p in signature.parameters.values()]
    kind = "A class" if inspect.isclass(obj) else "A function"
    used = f"{kind}, used in {files}; " + ("its parameters:\n" if lines else "no parameters.\n")
    return "\n".join([head, f"{_summary(obj)}\n", used, *lines, ""])


def on_files(files, config):
    """Add the generated page to the site (nothing is written into docs/)."""
    from mkdocs.structure.files import File

    files.append(File.generated(config, PAGE, content=render()))
    return files
