"""Ground control, georeferencing with check points, DSM and orthophoto."""
