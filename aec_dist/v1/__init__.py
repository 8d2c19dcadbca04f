"""Generated gRPC code for protos/aec_dist/v1/*.proto (protos/generate.py; never edit by hand)."""
