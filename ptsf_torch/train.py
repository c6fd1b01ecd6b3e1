"""``python -m ptsf_torch.train``: the command's entry point (it lives in ptsf_torch.app.train)."""

from ptsf_torch.app.train import main

__all__ = ["main"]

if __name__ == "__main__":
    main()
