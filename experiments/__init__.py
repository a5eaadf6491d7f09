"""Scripts that reproduce the README's results (not part of the installed package)."""
