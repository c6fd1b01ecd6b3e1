"""Every code block of the README and of docs/ runs, smoke-sized, so that no snippet can rot.

The convention (docs/contributing.md, "Code blocks are tested"):

- ```python blocks of a page run in order in one namespace; ```bash blocks run with bash in the
  same working directory (a fresh temporary folder per page), in document order with the Python
  blocks. Other languages (yaml, cpp, text) are not run.
- In a bash block, every ``python -m ptsf_torch.train | .feasibility`` command (also spelled
  ``python -m ptsf_torch train`` or ``ptsf-train``) gets the small-size overrides
  :data:`SMALL` appended, and a ``hydra.run.dir`` (``hydra.sweep.dir`` with ``-m``) inside the
  temporary folder unless it names one itself.
- HTML comments directly above a block change that: ``<!-- test: skip (reason) -->`` (the block
  is not run; the reason is required), ``<!-- test: overrides k=v ... -->`` (instead of
  :data:`SMALL`), ``<!-- test: replace 'old' 'new' -->`` (substitute text before running; shell
  quoting; may repeat). Anywhere on a page: ``<!-- test: page skip (reason) -->``,
  ``<!-- test: page slow -->`` (run with ``pytest -m slow``), ``<!-- test: page timeout N -->``.
- A bash block that installs packages or talks to a cluster (``pip install``, ``sbatch``,
  ``submitit_slurm``) must be marked ``skip``: :func:`test_every_block_is_runnable_or_skipped`
  fails otherwise.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]

#: appended to every train / feasibility command of a bash block
SMALL = "runs=2 sim.horizon=0.1 data.num_points=49 output.figures=false progress=false".split()
#: a bash block with one of these needs an explicit skip (it installs or submits)
NEEDS_SKIP = re.compile(r"\bpip install\b|\bsbatch\b|submitit_slurm|\bconda\b")
COMMAND = re.compile(
    r"^(?P<cmd>(?:python -m ptsf_torch(?:\.| )(?P<a>train|feasibility|bench)|ptsf-(?P<b>train|feasibility|bench))\b.*)$"
)
DIRECTIVE = re.compile(r"^<!-- test: (?P<body>.*?) -->\s*$")
FENCE = re.compile(r"^```(?P<lang>[\w+-]*)\s*$")
DEFAULT_TIMEOUT = 300


@dataclass
class Block:
    lang: str
    code: str
    line: int
    skip: str | None = None
    overrides: list[str] | None = None
    replace: list[tuple[str, str]] = field(default_factory=list)


@dataclass
class Page:
    path: Path
    blocks: list[Block]
    skip: str | None = None
    slow: bool = False
    timeout: int = DEFAULT_TIMEOUT


def _apply(block: Block, body: str, where: str) -> None:
    verb, _, rest = body.partition(" ")
    if verb == "skip":
        reason = re.fullmatch(r"\((.+)\)", rest.strip())
        if not reason:
            raise ValueError(f"{where}: expected 'skip (reason)' (got {body!r})")
        block.skip = reason.group(1)
    elif verb == "overrides":
        block.overrides = shlex.split(rest)
    elif verb == "replace":
        parts = shlex.split(rest)
        if len(parts) != 2:
            raise ValueError(f"{where}: expected replace 'old' 'new' (got {body!r})")
        block.replace.append((parts[0], parts[1]))
    else:
        raise ValueError(f"{where}: expected skip, overrides or replace (got {body!r})")


def _page_directive(page: Page, body: str, where: str) -> None:
    rest = body[len("page ") :].strip()
    if rest.startswith("skip"):
        reason = re.fullmatch(r"skip \((.+)\)", rest)
        if not reason:
            raise ValueError(f"{where}: expected 'page skip (reason)' (got {body!r})")
        page.skip = reason.group(1)
    elif rest == "slow":
        page.slow = True
    elif re.fullmatch(r"timeout \d+", rest):
        page.timeout = int(rest.split()[1])
    else:
        raise ValueError(f"{where}: expected page skip (reason) | slow | timeout N ({body!r})")


def parse(path: Path) -> Page:
    """The page's code blocks with their directives (the comment lines directly above them)."""
    lines = path.read_text().splitlines()
    page, pending, i = Page(path, []), [], 0
    while i < len(lines):
        where = f"{path.name}:{i + 1}"
        directive, fence = DIRECTIVE.match(lines[i]), FENCE.match(lines[i])
        if directive and directive["body"].startswith("page "):
            _page_directive(page, directive["body"], where)
        elif directive:
            pending.append((directive["body"], where))
        elif fence:
            end = next(j for j in range(i + 1, len(lines)) if lines[j].startswith("```"))
            block = Block(fence["lang"], "\n".join(lines[i + 1 : end]) + "\n", i + 1)
            for body, at in pending:
                _apply(block, body, at)
            page.blocks.append(block)
            pending, i = [], end
        elif lines[i].strip():
            if pending:
                raise ValueError(f"{pending[0][1]}: a test directive must sit right above a block")
        i += 1
    return page


def _logical_lines(code: str) -> list[str]:
    return code.replace("\\\n", " ").splitlines()


def shrink_bash(block: Block) -> str:
    """The block with small-size overrides appended to its ptsf_torch commands."""
    out = []
    for line in _logical_lines(block.code):
        match = COMMAND.match(line.strip())
        if not match:
            out.append(line)
            continue
        cmd = re.sub(r"\s+#.*$", "", match["cmd"])  # a trailing comment
        kind = match["a"] or match["b"]
        extra = list(block.overrides if block.overrides is not None else SMALL)
        if kind == "bench" and block.overrides is None:
            extra = ["bench.quick=true"]
        tokens = cmd.split()
        args = tokens[1:] if match["b"] else tokens[4 if tokens[2] == "ptsf_torch" else 3 :]
        multirun = "-m" in args or "--multirun" in args  # the arguments after the command
        key = "hydra.sweep.dir" if multirun else "hydra.run.dir"
        if f"{key}=" not in cmd:
            extra.append(f"{key}=$PTSF_DOCS_TMP/{'multirun' if multirun else 'run'}_{len(out)}")
        out.append(cmd + " " + " ".join(extra))
    return "\n".join(out) + "\n"


def prepared(block: Block) -> str:
    code = block.code
    for old, new in block.replace:
        if old not in code:
            raise ValueError(f"line {block.line}: replace: {old!r} is not in the block")
        code = code.replace(old, new)
    return (
        shrink_bash(Block(block.lang, code, block.line, overrides=block.overrides))
        if (block.lang == "bash")
        else code
    )


DRIVER = """
import json, subprocess, sys
blocks = json.loads(open(sys.argv[1]).read())
ns = {"__name__": "__main__"}
for lang, line, code in blocks:
    print(f"--- {lang} block at line {line}", flush=True)
    if lang == "python":
        exec(compile(code, f"{sys.argv[2]}:{line}", "exec"), ns)
    else:
        proc = subprocess.run(["bash", "-euo", "pipefail", "-c", code])
        if proc.returncode:
            sys.exit(f"bash block at line {line} exited {proc.returncode}")
"""


def run_page(page: Page, tmp_path: Path) -> subprocess.CompletedProcess:
    runnable = [(b.lang, b.line, prepared(b)) for b in page.blocks if b.lang in ("python", "bash")]
    runnable = [r for r, b in zip(runnable, _executed(page)) if b]
    (tmp_path / ".blocks.json").write_text(json.dumps(runnable))
    (tmp_path / ".driver.py").write_text(DRIVER)
    env = dict(os.environ, PYTHONPATH=str(ROOT), MPLBACKEND="Agg", PTSF_DOCS_TMP=str(tmp_path))
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    return subprocess.run(
        [sys.executable, ".driver.py", ".blocks.json", str(page.path.relative_to(ROOT))],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=page.timeout,
    )


def _executed(page: Page) -> list[bool]:
    return [b.skip is None for b in page.blocks if b.lang in ("python", "bash")]


def _page_param(path: Path):
    page = parse(path)
    marks = [pytest.mark.slow] if page.slow else []
    return pytest.param(path, marks=marks, id=str(path.relative_to(ROOT)))


@pytest.mark.parametrize("path", [_page_param(p) for p in PAGES])
def test_page_code_blocks_run(path, tmp_path):
    page = parse(path)
    if page.skip:
        pytest.skip(page.skip)
    if not any(_executed(page)):
        pytest.skip("no runnable block")
    proc = run_page(page, tmp_path)
    assert proc.returncode == 0, (proc.stdout[-4000:], proc.stderr[-6000:])


@pytest.mark.parametrize("path", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_block_is_runnable_or_skipped(path):
    """Installs and cluster submissions are skipped with a reason, never silently run or
    dropped; a replace directive names text that is in its block."""
    page = parse(path)
    for block in page.blocks:
        if block.skip is None and block.lang == "bash" and not page.skip:
            assert not NEEDS_SKIP.search(block.code), (
                f"{path.name}:{block.line}: mark it <!-- test: skip (reason) -->"
            )
        if block.skip is None:
            prepared(block)


def test_shrink_appends_the_small_overrides_and_a_run_dir():
    block = Block("bash", "python -m ptsf_torch.train +experiment=two_link  # the paper\n", 1)
    out = shrink_bash(block)
    assert out.startswith("python -m ptsf_torch.train +experiment=two_link runs=2 ")
    assert "hydra.run.dir=$PTSF_DOCS_TMP/run_0" in out and "# the paper" not in out
    sweep = shrink_bash(Block("bash", "ptsf-train -m \\\n  seed=0,1\n", 1, overrides=["runs=2"]))
    assert (
        sweep.strip()
        == "ptsf-train -m    seed=0,1 runs=2 hydra.sweep.dir=$PTSF_DOCS_TMP/multirun_0"
    )
    assert shrink_bash(Block("bash", "ls outputs\n", 1)) == "ls outputs\n"
    sub = shrink_bash(Block("bash", "python -m ptsf_torch train -m seed=0,1\n", 1, overrides=[]))
    assert sub.strip().endswith("seed=0,1 hydra.sweep.dir=$PTSF_DOCS_TMP/multirun_0")


def test_directives_need_a_reason_and_a_block(tmp_path):
    page = tmp_path / "page.md"
    page.write_text("<!-- test: skip -->\n```bash\nls\n```\n")
    with pytest.raises(ValueError, match="skip \\(reason\\)"):
        parse(page)
    page.write_text("<!-- test: skip (x) -->\nsome prose\n```bash\nls\n```\n")
    with pytest.raises(ValueError, match="right above a block"):
        parse(page)
    page.write_text("<!-- test: skip (x) -->\n```bash\nls\n```\n```python\nprint(1)\n```\n")
    blocks = parse(page).blocks
    assert blocks[0].skip == "x" and blocks[1].skip is None
