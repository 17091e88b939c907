"""Stage 4, reconstruct: structure from motion with pycolmap, alignment to the world, and
dense stereo on the CPU or with COLMAP's CUDA PatchMatch (``stage.run_reconstruction``)."""
