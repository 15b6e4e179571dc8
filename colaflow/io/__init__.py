"""Files a trained method is read from and written to: checkpoint folders (weights + metadata)."""
