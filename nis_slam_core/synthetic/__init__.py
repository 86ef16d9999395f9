"""The project's own synthetic indoor scenes with exact ground truth."""
