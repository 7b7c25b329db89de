"""Benchmarks behind ``panoptes bench``: each module measures one part against its naive baseline."""
