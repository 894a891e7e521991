"""memvln-edge serve: a gRPC policy server (one loaded bundle, one session per robot) and its
robot client (`memvln-edge run --server`). The wire contract is memvln.proto beside this file;
memvln_pb2*.py are generated from it (tests/test_serve.py keeps them in sync):

    python -m grpc_tools.protoc -I. --python_out=. --grpc_python_out=. memvln_edge/serve/memvln.proto

Importing this package imports nothing; grpcio (the `serve` extra) is needed by server and client.
"""
