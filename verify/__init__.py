"""verify: see docs/verify.md."""
