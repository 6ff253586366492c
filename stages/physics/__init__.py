"""Mass-spring physics of the paper's eq. (1): the network, its loads and its integrators (a library)."""
