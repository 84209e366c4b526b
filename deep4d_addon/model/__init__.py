"""The trained model: its folder (manifest, latents, pose input, split protocol), the corrective base, the ONNX decoders and the ridge fits the base shares with eval."""
