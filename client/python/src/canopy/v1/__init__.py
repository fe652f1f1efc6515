"""The canopy.v1 gRPC API, generated from proto/canopy/v1/*.proto by scripts/generate.py.

`map_pb2`, `planner_pb2` (messages) and `map_pb2_grpc`, `planner_pb2_grpc` (stubs) are for
calls the `canopy.Client` does not offer; `canopy.Client.map_stub` and `planner_stub` are
stubs on the client's channel (token and TLS included).
"""
