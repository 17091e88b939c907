"""Stage 4, reconstruct (``stage.run_reconstruction``): the flight folder read (``flight``),
structure from motion with pycolmap (``sfm``), alignment to the world (``align``), dense stereo
on the CPU (``mvs``) or with COLMAP's CUDA PatchMatch (``mvs_cuda``); the steps share one
context (``run``); the models and point clouds as arrays, the sparse model and points.ply read
back for evaluation (``model``)."""
