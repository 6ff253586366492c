"""Simulations on a built model: expressions (and their inverse), surgery."""
