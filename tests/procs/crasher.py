"""Prints READY, then exits with status 3 (a crashing process for supervisor tests)."""
print("READY crasher", flush=True)
raise SystemExit(3)
