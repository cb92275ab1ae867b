"""The pipeline: pure transforms (labels, ring, emulation), the one shard writer, orchestration and the CLI."""
