"""Generated gRPC stubs (scripts/gen_stubs.py)."""
