"""The skeleton side: rotations (arrays and one-frame tuples), skeletons and forward kinematics, joint maps and the canonical skeleton, retargeting, and linear blend skinning (free and classic)."""
