"""Structure-from-Motion stages on pycolmap (COLMAP 4), CPU."""
