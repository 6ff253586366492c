"""mesh stages."""
