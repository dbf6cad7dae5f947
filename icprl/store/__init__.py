"""Where bytes live: storage refs (a path or an object-store URI), atomic dataset folders with
manifests, and the Parquet table schemas."""
