"""smv2d: reproduce, ablate and measure StereoMV2D on nuScenes, Argoverse 2 and a synthetic world."""

__version__ = "0.1.0"
