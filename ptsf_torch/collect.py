"""``python -m ptsf_torch.collect``: the command's entry point (it lives in ptsf_torch.app.collect)."""

from ptsf_torch.app.collect import main

__all__ = ["main"]

if __name__ == "__main__":
    main()
