"""Mesh and point geometry every stage measures with: the nearest-point search and the surface stretch (numpy only)."""
