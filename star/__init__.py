"""star: see docs/star.md."""
