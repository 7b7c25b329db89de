"""Demonstration data: the step record, the shard writer, windows, the datamodule and feature cache."""
