"""The `smv2d` command line (installed as the package smv2d.cli): thin commands over the library."""
