"""Pictures of what the robot saw: the camera mosaic, episode videos and the 3-D camera viewer."""
