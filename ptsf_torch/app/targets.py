"""Which ``_target_`` a config read from a folder may name (app layer).

**Why.** ``hydra.utils.instantiate`` imports and calls whatever a ``_target_`` names, with the
node's other keys as arguments. A config the user composes in this process is their own code;
a config read back from a run folder (metrics.json's ``job.config``, ``.hydra/config.yaml``) is
data that anyone with write access to the folder may have edited. Hydra's own blocklist stops
``os.system`` but not e.g. ``torch.load`` (``weights_only: false`` over an embedded pickle runs
arbitrary code), ``builtins.open`` (``mode: w`` truncates a file) or ``shutil.copyfile``.

**What.** :func:`check_targets` walks a whole config tree, before anything is instantiated or
imported, and raises :class:`TargetNotAllowed` naming every refused target and its config path.
Allowed are ptsf_torch's own classes and functions (a dotted path starting with
``ptsf_torch.``) and the names registered with :func:`allow_target`::

    from ptsf_torch.app.targets import allow_target   # also ptsf_torch.app.runs.allow_target
    allow_target("mypkg.robots.MyRobot")   # one class or function
    allow_target("mypkg.robots.*")         # everything under the module mypkg.robots
    run = load_run("outputs/my_robot/...")  # its robot node may now name mypkg.robots.MyRobot

The registry is per process (register in the script that reads the folder, before reading).
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from typing import Any

from ptsf_torch.core.exceptions import ConfigError, expected

__all__ = ["TargetNotAllowed", "allow_target", "allowed_targets", "check_targets", "is_allowed"]

#: targets under this package are always allowed
OWN_PREFIX = "ptsf_torch."
#: a dotted Python path: identifiers joined by single dots
_DOTTED = re.compile(r"[A-Za-z_]\w*(?:\.[A-Za-z_]\w*)*")
#: exact names and ``module.*`` prefixes (stored as ``module.``) registered by the user
_registered: set[str] = set()


class TargetNotAllowed(ConfigError):
    """A config read from a folder names a ``_target_`` outside the allow-list."""


def allow_target(name: str) -> None:
    """Allow ``_target_: name`` in configs read from folders (this process, from now on).

    Args:
        name: a dotted path (``"mypkg.MyRobot"``), or ``"mypkg.robots.*"`` for every target
            under the module or package ``mypkg.robots``.
    """
    whole = isinstance(name, str) and name.endswith(".*")
    path = name[:-2] if whole else name
    if not isinstance(name, str) or not _DOTTED.fullmatch(path):
        raise ConfigError(
            expected("name", "a dotted Python path such as 'mypkg.MyRobot' or 'mypkg.*'", name)
        )
    _registered.add(f"{path}." if whole else path)


def allowed_targets() -> list[str]:
    """The registered names (``module.*`` entries as written to :func:`allow_target`)."""
    return sorted(f"{n}*" if n.endswith(".") else n for n in _registered)


def is_allowed(target: object) -> bool:
    """True for a dotted-path string under ``ptsf_torch.`` or registered by :func:`allow_target`."""
    if not isinstance(target, str) or not _DOTTED.fullmatch(target):
        return False
    if target.startswith(OWN_PREFIX) or target in _registered:
        return True
    return any(n.endswith(".") and target.startswith(n) for n in _registered)


def _refused(node: Any, where: str, out: list[tuple[str, object]]) -> None:
    """Collect (config path, target) of every refused ``_target_`` under ``node``."""
    if isinstance(node, Mapping):
        if "_target_" in node and not is_allowed(node["_target_"]):
            out.append((where or "<root>", node["_target_"]))
        for key, value in node.items():
            _refused(value, f"{where}.{key}" if where else str(key), out)
    elif isinstance(node, Sequence) and not isinstance(node, (str, bytes)):
        for i, value in enumerate(node):
            _refused(value, f"{where}[{i}]", out)


def check_targets(config: Any, *, source: str, prefix: str = "") -> None:
    """Refuse ``config`` (a plain container or an OmegaConf node) if any ``_target_`` in it is
    not allowed; nothing is imported or called. An OmegaConf node is checked as written and
    resolved (an interpolation or resolver could produce a node with a ``_target_``).

    Args:
        config: the tree to check.
        source: where it was read from, for the message (e.g. ``"run folder out/run1"``).
        prefix: the config path of ``config`` itself (e.g. ``"robot"``).

    Raises:
        TargetNotAllowed: naming each refused target's config path and target.
        ConfigError: an OmegaConf node whose interpolations cannot be resolved.
    """
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    trees = [config]
    if OmegaConf.is_config(config):
        try:
            trees = [
                OmegaConf.to_container(config, resolve=False),
                OmegaConf.to_container(config, resolve=True),
            ]
        except OmegaConfBaseException as err:
            raise ConfigError(
                expected(prefix or "config", f"a resolvable config ({source})", str(err))
            ) from None
    refused: list[tuple[str, object]] = []
    for tree in trees:
        _refused(tree, prefix, refused)
    if refused:
        unique = list(dict.fromkeys((w, repr(t)) for w, t in refused))
        listed = "; ".join(f"{w}: _target_ {t}" for w, t in unique)
        raise TargetNotAllowed(
            f"{source}: refused to instantiate {listed} (a config read from a folder may only "
            f"name ptsf_torch's own classes and functions ({OWN_PREFIX}...) or targets "
            "registered with ptsf_torch.app.targets.allow_target('module.Name'); nothing was "
            "built)"
        )
