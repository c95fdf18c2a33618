"""Robot descriptions and reasoning: URDF and SRDL in, the robot model, OWL 2 RL, kinematics, validation."""
