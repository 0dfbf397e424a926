"""Data: one run (Trajectory) and its Parquet file, datasets of runs, and the campaign manifest."""
