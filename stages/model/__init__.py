"""model stages."""
