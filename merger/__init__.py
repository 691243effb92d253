"""Layers, fusion, frontiers and assignment: the merger core and its node."""
