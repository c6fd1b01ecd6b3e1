"""``python -m ptsf_torch.bench``: the command's entry point (it lives in ptsf_torch.app.bench)."""

from ptsf_torch.app.bench import main

__all__ = ["main"]

if __name__ == "__main__":
    main()
