"""Mass-spring physics of PAPER.md eq. (1): the network, its loads and its integrators (a library)."""
