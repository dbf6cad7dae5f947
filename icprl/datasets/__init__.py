"""Context datasets: schemas, labelers, pure generators, atomic Parquet I/O, torch loaders."""
