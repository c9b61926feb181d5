"""gRPC stubs generated from proto/vla/v1/policy.proto by generate_stubs.py. Do not edit."""
