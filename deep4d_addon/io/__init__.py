"""Captures in and out: the capture folder (read, check, write), importers of what capture pipelines deliver, mesh/image/BVH readers and writers, textures, and what a capture's pose input is."""
