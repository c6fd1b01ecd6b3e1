"""The package's comments, docstrings and config comments describe the code as it is: no issue
numbers or history (that is the CHANGELOG's), and every reference they make resolves: a dotted
``ptsf_torch.`` name to a real object, a repository path to a real file."""

from __future__ import annotations

import importlib
import pathlib
import re

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
#: what the text checks read: the package's modules and the Hydra configs
SOURCES = sorted(ROOT.glob("ptsf_torch/**/*.py")) + sorted(ROOT.glob("conf/**/*.yaml"))

ISSUE = re.compile(r"\bissues? #?\d+|\bissue's\b", re.IGNORECASE)
#: history phrases ("X used to fail ..."); "no longer" is not one: it also describes behaviour
HISTORY = re.compile(r"\bused to (?:be|fail|keep|leave|end|switch|raise|return)\b")
#: a dotted name (not a format tag such as "ptsf_torch.gp/2": followed by "/" or "-")
DOTTED = re.compile(r"(?<![\w/.])ptsf_torch(?:\.[A-Za-z_]\w*)+(?![\w/-])")
PATH = re.compile(r"(?<![\w./~])((?:ptsf_torch|tests|conf|docs)/[\w/.-]*\w)")
#: paths that are real but not in the checkout: the configs' location inside an installed wheel
INSTALLED_PATHS = {"ptsf_torch/conf"}


def _hits(pattern: re.Pattern) -> list[str]:
    return [
        f"{path.relative_to(ROOT)}:{n}: {line.strip()}"
        for path in SOURCES
        for n, line in enumerate(path.read_text().splitlines(), 1)
        if pattern.search(line)
    ]


def resolves(ref: str) -> bool:
    """``ref`` names a module, or an attribute chain under the longest importable module."""
    parts = ref.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ImportError:
            continue
        for name in parts[i:]:
            if not hasattr(obj, name):
                return False
            obj = getattr(obj, name)
        return True
    return False


def test_no_issue_numbers_in_package_or_configs():
    assert _hits(ISSUE) == []


def test_no_history_in_package_or_configs():
    assert _hits(HISTORY) == []


def test_dotted_references_resolve():
    refs = {(ref, p) for p in SOURCES for ref in DOTTED.findall(p.read_text())}
    assert refs, "the scan found no reference at all: the pattern is broken"
    assert sorted(f"{p.relative_to(ROOT)}: {r}" for r, p in refs if not resolves(r)) == []


def test_repository_paths_exist():
    refs = {(m, p) for p in SOURCES for m in PATH.findall(p.read_text())}
    assert refs
    missing = [
        f"{p.relative_to(ROOT)}: {m}"
        for m, p in refs
        if m not in INSTALLED_PATHS and not (ROOT / m.split("::")[0]).exists()
    ]
    assert sorted(missing) == []


@pytest.mark.parametrize(
    ("ref", "ok"),
    [
        ("ptsf_torch.sim.rollout.rollout", True),
        ("ptsf_torch.learning.gp.MultiOutputGP", True),
        ("ptsf_torch.simulate.rollout", False),
        ("ptsf_torch.learning.gp.NoSuchThing", False),
    ],
)
def test_resolver(ref, ok):
    assert resolves(ref) is ok
