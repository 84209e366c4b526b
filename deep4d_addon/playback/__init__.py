"""What a character shows at each frame: frame sources for the Blender handler and the bounded cache that decodes ahead."""
