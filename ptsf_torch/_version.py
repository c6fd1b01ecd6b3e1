"""The version of ptsf_torch, written only here (pyproject.toml reads this file as text)."""

__version__ = "0.2.0"
