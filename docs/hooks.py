"""mkdocs hook: the configuration reference (reference/config.md) generated from conf/ at build
time, so that it cannot go stale. ``render()`` is also what tests/test_docs_site.py checks."""

from __future__ import annotations

from pathlib import Path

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
    return "\n".join(parts)


def on_files(files, config):
    """Add the generated page to the site (nothing is written into docs/)."""
    from mkdocs.structure.files import File

    files.append(File.generated(config, PAGE, content=render()))
    return files
