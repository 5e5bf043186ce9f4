"""Small helpers: distributed training, files, command lines, statistics, provenance."""
