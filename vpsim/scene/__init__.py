"""Stage 1, scene: a mesh file becomes the target (loaded, repaired, its hidden faces
dropped), its patches (remeshed), and a textured render mesh (``stage.build_scene``); the
airspace around it that plan and fly share (``airspace``)."""
