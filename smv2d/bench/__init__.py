"""`smv2d bench`: speed and memory per module, and RoI-level against dense stereo."""
