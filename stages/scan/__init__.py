"""Surface-scan registration and the scan routes (PAPER.md §6)."""
