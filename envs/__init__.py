"""envs: see docs/envs.md."""
