"""Surface-scan registration and the scan routes (the paper's 3D-digitizer route)."""
