"""ct stages."""
