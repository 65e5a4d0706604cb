"""What the experiments share: variants, command-line types, tables, statistics and provenance."""
