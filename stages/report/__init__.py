"""Renders and the HTML report."""
