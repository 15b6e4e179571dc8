"""Files a trained method is read from and written to: checkpoint folders (weights + metadata), and
the per-file locks that keep one writer per run folder or dataset."""
