"""The documentation site and the project metadata: the generated config reference covers every
config file verbatim, every page is in the navigation, the README stays an overview whose set-up
is the CI's, the version pins agree, CITATION.cff names the paper and the package's version."""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

import yaml

import ptsf_torch

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"


def _hooks():
    spec = importlib.util.spec_from_file_location("docs_hooks", DOCS / "hooks.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _nav_pages(nav) -> list[str]:
    out = []
    for item in nav:
        value = next(iter(item.values())) if isinstance(item, dict) else item
        out += _nav_pages(value) if isinstance(value, list) else [value]
    return out


def test_config_reference_holds_every_config_file_verbatim():
    page = _hooks().render()
    files = sorted((ROOT / "conf").rglob("*.yaml"))
    assert len(files) > 30
    for path in files:
        assert path.read_text().rstrip() in page, path.relative_to(ROOT)
    assert "### kernel=matern52" in page and "### experiment=two_link" in page


def test_every_page_is_in_the_navigation():
    config = yaml.safe_load((ROOT / "mkdocs.yml").read_text().replace("!!python", "#"))
    nav = set(_nav_pages(config["nav"]))
    pages = {p.relative_to(DOCS).as_posix() for p in DOCS.rglob("*.md")}
    assert pages - nav == set(), "pages missing from mkdocs.yml nav"
    assert nav - pages == {"reference/config.md"}  # the generated one
    assert {"reproducibility.md", "exported_controller.md", "history.md"} <= nav


def test_readme_is_an_overview_whose_set_up_is_the_ci():
    readme = (ROOT / "README.md").read_text()
    ci = (ROOT / ".ci" / "run").read_text()
    assert len(readme.splitlines()) <= 200
    assert "python -m ptsf_torch.train" in readme and "pytest" in readme
    assert max(len(line) for line in readme.splitlines() if line.startswith("|")) < 200
    installs = re.findall(r"python -m pip install --quiet (.*)", ci)
    assert len(installs) == 2
    for args in installs:  # .ci/run's installs, as the README writes them
        assert f"pip install {args}" in readme, args
    assert "mkdocs build --strict" in ci.splitlines()[-1]


def test_version_pins_agree():
    readme = (ROOT / "README.md").read_text()
    ci = (ROOT / ".ci" / "run").read_text()
    contributing = (DOCS / "contributing.md").read_text()
    pins = set(re.findall(r"torch==([0-9.]+)", readme + ci + contributing))
    assert len(pins) == 1, pins
    pyproject = (ROOT / "pyproject.toml").read_text()
    floor = re.search(r'"torch>=([0-9.]+)"', pyproject).group(1)
    assert tuple(map(int, floor.split("."))) <= tuple(map(int, pins.pop().split(".")))
    assert '"hydra-core>=1.3.2,<1.4"' in pyproject  # <1.4 also excludes 1.4 pre-releases


def test_citation_names_the_paper_and_the_version():
    cff = yaml.safe_load((ROOT / "CITATION.cff").read_text())
    assert cff["version"] == ptsf_torch.__version__
    paper = cff["preferred-citation"]
    assert paper["title"].startswith("Learning-based Prescribed-Time Safety")
    names = [f"{a['given-names']} {a['family-names']}" for a in paper["authors"]]
    assert names[0] == "Tzu-Yuan Huang" and names[-1] == "Sandra Hirche" and len(names) == 7


def test_readme_links_point_at_files():
    readme = (ROOT / "README.md").read_text()
    links = re.findall(r"\]\(([^)#]+)\)", readme)
    assert len(links) >= 10
    for link in links:
        assert (ROOT / link).is_file(), link


def test_api_reference_covers_the_entry_points():
    api = (DOCS / "reference" / "api.md").read_text()
    for name, module in ptsf_torch._LAZY.items():
        assert f"::: {module}.{name}" in api, name
    for module in ("safety.blowup", "safety.chain", "learning.gp", "sim.metrics", "testing"):
        assert f"::: ptsf_torch.{module}\n" in api, module


def _section(page: str, heading: str) -> str:
    start = page.index(f"\n{heading}\n")
    end = page.find("\n### ", start + 1)
    return page[start : end if end >= 0 else len(page)]


def test_config_reference_lists_every_target_with_its_parameters():
    """Every ``_target_`` of conf/ (found by walking each file, not from the hook) has a section
    with each parameter of its signature, the required ones marked, and none failed to import."""
    import inspect

    from hydra.utils import get_object

    page = _hooks().render()
    found = set()
    for path in (ROOT / "conf").rglob("*.yaml"):
        found |= set(re.findall(r"^\s*(?:- )?_target_:\s*([\w.]+)", path.read_text(), re.M))
    assert len(found) >= 15
    assert {"ptsf_torch.dynamics.robots.urdf_robot", "ptsf_torch.safety.TaskSpaceBarrier"} <= found
    assert "Not importable" not in page
    for target in sorted(found):
        section = _section(page, f"### {target}")
        for name, param in inspect.signature(get_object(target)).parameters.items():
            if param.kind in (param.VAR_POSITIONAL, param.VAR_KEYWORD):
                continue
            if param.default is inspect.Parameter.empty:
                assert (
                    f"- `{name}`" in section
                    and "**required**" in section.split(f"- `{name}`", 1)[1].split("\n", 1)[0]
                ), (target, name)
            else:
                assert f"- `{name}`" in section, (target, name)
    urdf = _section(page, "### ptsf_torch.dynamics.robots.urdf_robot")
    assert "- `urdf` (`str | Path`): **required**; set in conf/" in urdf
    assert "- `backend` (`str`): default `'auto'`; set in conf/" in urdf
    assert "`robot=iiwa7`" in urdf and "URDF arm" in urdf
