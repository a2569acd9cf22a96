"""Ablations: specs (ablations/*.toml), profiles, the row runner and its cache; a checkpoint's test-time variants
(variants.py)."""
