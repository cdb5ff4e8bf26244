"""`gpmpc stress`: fault, soak and two-host measurements of the sim loop (docs/reliability.md)."""
