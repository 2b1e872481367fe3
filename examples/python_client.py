#!/usr/bin/env python3
"""Calls drama.v1.PlannerService/Plan from Python.

    pip install grpcio grpcio-tools
    python examples/python_client.py --request examples/plan_request.json [--target localhost:50051]
        [--token TOKEN] [--tls-ca ca.pem [--tls-cert client.pem --tls-key client.key]] [--render-out plan.png]

The stubs are generated from proto/ at start-up with grpcio-tools, so they always match the server's contract.
The request file is the REST body of POST /v1/plan (proto3 JSON), which the protobuf JSON parser reads as is.
"""
import argparse
import os
import importlib
import pathlib
import sys
import tempfile

import grpc
from google.protobuf import json_format
from grpc_tools import protoc

ROOT = pathlib.Path(__file__).resolve().parent.parent
PROTO_DIR = ROOT / "proto"


def compile_protos(out_dir: pathlib.Path) -> None:
    import grpc_tools

    include = pathlib.Path(grpc_tools.__file__).parent / "_proto"
    files = [str(p.relative_to(PROTO_DIR)) for p in sorted(PROTO_DIR.rglob("*.proto"))]
    rc = protoc.main(
        ["protoc", f"-I{PROTO_DIR}", f"-I{include}", f"--python_out={out_dir}", f"--grpc_python_out={out_dir}"]
        + files
    )
    if rc != 0:
        sys.exit(f"protoc failed with {rc}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--request", type=pathlib.Path, default=ROOT / "examples" / "plan_request.json")
    ap.add_argument("--target", default="localhost:50051")
    ap.add_argument("--planner", default="", help="override options.planner")
    ap.add_argument("--timeout", type=float, default=30.0, help="gRPC deadline, s")
    ap.add_argument("--token", default=os.environ.get("DRAMA_TOKEN", ""),
                    help="bearer token, for a server with --auth-tokens-file (default: $DRAMA_TOKEN)")
    ap.add_argument("--request-id", default="", help="sent as x-request-id (the server makes one otherwise)")
    ap.add_argument("--tls-ca", type=pathlib.Path, help="CA bundle (PEM) to verify a --tls-cert server: turns TLS on")
    ap.add_argument("--tls-cert", type=pathlib.Path, help="client certificate (PEM), for a server with --tls-client-ca")
    ap.add_argument("--tls-key", type=pathlib.Path, help="the client certificate's key (PEM)")
    ap.add_argument("--render-out", type=pathlib.Path,
                    help="also ask for the bird's-eye picture (options.render) and write the PNG here")
    args = ap.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        compile_protos(pathlib.Path(tmp))
        sys.path.insert(0, tmp)
        planner_pb2 = importlib.import_module("drama.v1.planner_pb2")
        planner_pb2_grpc = importlib.import_module("drama.v1.planner_pb2_grpc")

        request = json_format.Parse(args.request.read_text(), planner_pb2.PlanRequest())
        if args.planner:
            request.options.planner = args.planner
        if args.render_out:
            request.options.render = True
        options = [("grpc.max_send_message_length", 64 << 20), ("grpc.max_receive_message_length", 64 << 20)]
        if args.tls_ca:
            credentials = grpc.ssl_channel_credentials(
                root_certificates=args.tls_ca.read_bytes(),
                private_key=args.tls_key.read_bytes() if args.tls_key else None,
                certificate_chain=args.tls_cert.read_bytes() if args.tls_cert else None,
            )
            channel = grpc.secure_channel(args.target, credentials, options=options)
        else:
            channel = grpc.insecure_channel(args.target, options=options)
        with channel:
            stub = planner_pb2_grpc.PlannerServiceStub(channel)
            metadata = []
            if args.token:
                metadata.append(("authorization", f"Bearer {args.token}"))
            if args.request_id:
                metadata.append(("x-request-id", args.request_id))
            try:
                response, call = stub.Plan.with_call(request, timeout=args.timeout, metadata=metadata)
            except grpc.RpcError as err:
                sys.exit(f"{err.code().name}: {err.details()}")
            ids = [v for k, v in call.initial_metadata() if k == "x-request-id"]
            if ids:
                print(f"x-request-id: {ids[0]}", file=sys.stderr)
        if args.render_out:
            args.render_out.write_bytes(response.render_png)
            print(f"picture: {args.render_out} ({len(response.render_png)} bytes)", file=sys.stderr)
            response.ClearField("render_png")
        print(json_format.MessageToJson(response))


if __name__ == "__main__":
    main()
