"""What every stage shares: errors, atomic artifacts and hashes, settings, progress bars and
the camera model."""
