"""Training: stream cola-etl shards into PyTorch."""
