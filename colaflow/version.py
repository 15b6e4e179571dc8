"""The package version, in a leaf module so code inside the package reads it without importing the top."""

__version__ = "0.1.0"
