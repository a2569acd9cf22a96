"""Reports: the paper's published tables, and our measured metrics written beside them. This layer formats what
engine/, bench/ and ablation/ computed and imports none of them (tests/test_scripts.py checks it)."""
