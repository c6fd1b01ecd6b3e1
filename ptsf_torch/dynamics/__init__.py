"""Layer 1, dynamics: control-affine systems (paper eq. 1), the unknown d(x), robots and their
dynamics backends (imports core only)."""
