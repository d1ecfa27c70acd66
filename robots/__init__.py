"""Bundled runnable robot models (package data: bondgraph.robots)."""
