"""RadarScenes reading, synthetic scenarios, Parquet conversion and the DataModule."""
