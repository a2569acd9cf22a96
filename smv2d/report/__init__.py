"""Reports: the paper's published tables, and our measured metrics written beside them."""
