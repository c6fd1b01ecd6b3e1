"""Layer 0, core: errors, constants with reasons, argument checks, autodiff helpers, seeding, io,
progress and integrity (imports nothing else of ptsf_torch)."""
