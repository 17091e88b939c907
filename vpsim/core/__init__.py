"""What every stage shares: errors, atomic artifacts and hashes (``artifacts``), the stage
records (``records``), settings, progress bars, the camera model, ray casting (``raycast``),
voxels and winding numbers (``voxels``), index-array helpers (``arrays``) and the redirect of
native output (``native``)."""
