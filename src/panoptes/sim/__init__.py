"""The simulated RoboPanoptes (MuJoCo): scenes generated from the robot description, tasks, scripted
experts, collection and closed-loop evaluation. MuJoCo is imported only when a scene is built."""
