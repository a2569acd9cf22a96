"""The StereoMV2D network (paper Fig. 2): one file per box."""
