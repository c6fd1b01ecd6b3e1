"""``python -m ptsf_torch.report``: the command's entry point (it lives in ptsf_torch.app.report)."""

import sys

from ptsf_torch.app.report import main

__all__ = ["main"]

if __name__ == "__main__":
    sys.exit(main())
