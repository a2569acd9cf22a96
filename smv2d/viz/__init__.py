"""Figures: camera views, BEV, query locations, training curves, per-class AP."""
