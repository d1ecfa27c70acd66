"""FMU runtime C sources and templates (package data: bondgraph.fmu)."""
