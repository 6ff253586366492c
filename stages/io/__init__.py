"""io stages."""
