"""Image files: reading in the stored pixel layout, writing with the
original's metadata, atomically."""
