"""``eval``: how well a model reproduces a capture, the baselines beside it, and the figures (mesh errors, stretch, texture PSNR/SSIM)."""
