"""Bundled .bg component library (shipped as package data: bondgraph.library)."""
