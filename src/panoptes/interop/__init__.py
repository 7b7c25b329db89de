"""Data and models from outside panoptes: the RoboPanoptes release (zarr datasets, checkpoint) and
LeRobotDataset v3. Each format has its own module; nothing here is imported by the core."""
