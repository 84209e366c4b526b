"""Driving a trained character by motion capture: a BVH retargeted onto the capture's skeleton, resampled to its frame rate, encoded one code a frame."""
