"""Ablations: specs (ablations/*.toml), profiles, the row runner and its cache."""
