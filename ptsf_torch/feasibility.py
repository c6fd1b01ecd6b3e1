"""``python -m ptsf_torch.feasibility``: the command's entry point (it lives in ptsf_torch.app.feasibility)."""

from ptsf_torch.app.feasibility import main

__all__ = ["main"]

if __name__ == "__main__":
    main()
