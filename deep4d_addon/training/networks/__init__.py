"""The generative networks (torch).  torch is imported only by the modules in this package and by
``deep4d_addon.training``; Blender never imports them (it runs the exported ONNX parts, see ``decoding``).

* :mod:`.pose2shape` - Pose2Shape (Deep4D paper section 3.2): pose -> 128-d latent -> mesh vertices.
* :mod:`.pose2appearance` - Pose2Appearance (section 3.3): the Pose2Shape latent -> the frame's texture, one
  output per level of detail.
"""
