"""The policy server's wire format: protobuf messages over gRPC, declared here without code generation.

The messages are declared once, in ``MESSAGES`` below, and built at run time into protobuf classes
(``descriptor_pb2`` -> ``descriptor_pool`` -> ``message_factory``): no ``protoc`` at build time and no
generated module to keep in step with the protobuf runtime. ``policy_server.proto`` beside this file
is the same declaration as ``.proto`` text, for clients in other languages; ``render_proto()`` writes
it and ``tests/test_serve.py`` fails when the two differ.

Frames travel as JPEG (one per camera and step, step-major), joints and actions as packed float32.
Every request carries the shared token in the gRPC metadata entry ``TOKEN_METADATA``.
"""

from __future__ import annotations

from functools import cache
from types import ModuleType
from typing import Any

from panoptes.errors import UserError

PACKAGE = "panoptes.serve.v1"
SERVICE = "PolicyServer"
PROTOCOL_VERSION = 1
TOKEN_METADATA = "x-panoptes-token"  # gRPC metadata keys are lower case
TOKEN_ENV = "PANOPTES_SERVE_TOKEN"
DEFAULT_PORT = 50061
MAX_MESSAGE_BYTES = 64 * 1024 * 1024  # 21 cameras x T_o 640x480 JPEGs are a few MB; the default is 4 MB

# name -> fields (name, type, repeated, comment). Types are proto3 scalar names or message names.
MESSAGES: dict[str, list[tuple[str, str, bool, str]]] = {
    "SpecRequest": [],
    "PolicySpec": [
        ("protocol", "uint32", False, "PROTOCOL_VERSION"),
        ("camera_names", "string", True, "the policy's cameras, in its order"),
        ("T_o", "uint32", False, "observation steps per chunk request"),
        ("T_p", "uint32", False, "predicted actions per chunk"),
        ("T_a", "uint32", False, "actions the policy was trained to execute per chunk"),
        ("n_joints", "uint32", False, ""),
        ("description_id", "string", False, "the robot description the policy was trained for"),
        ("blink_mode", "string", False, "how failed cameras reach the policy: mask or black"),
        ("variant", "string", False, "the experiment's name"),
        ("device", "string", False, "where the server runs the policy"),
    ],
    "Observation": [
        ("steps", "uint32", False, "T_o for a chunk, 1 for a prefetch"),
        ("camera_names", "string", True, "must equal PolicySpec.camera_names"),
        ("height", "uint32", False, "every frame's size"),
        ("width", "uint32", False, ""),
        ("jpeg", "bytes", True, "steps x cameras JPEG frames, step-major, RGB"),
        # not a key: the wire's field names (they match panoptes.keys' on purpose, but are the .proto's)
        ("camera_valid", "bool", True, "steps x cameras"),
        ("joints", "float", True, "steps x n_joints, model radians"),  # not a key: as above
    ],
    "ChunkRequest": [
        ("request_id", "uint64", False, ""),
        ("sent_unix_s", "double", False, "the client's clock when it sent the request"),
        ("observation", "Observation", False, ""),
    ],
    "ChunkReply": [
        ("request_id", "uint64", False, ""),
        ("T_p", "uint32", False, ""),
        ("n_joints", "uint32", False, ""),
        ("actions", "float", True, "T_p x n_joints, model radians"),
        ("inference_s", "double", False, "the policy's own time on the server"),
        ("server_s", "double", False, "receipt to reply: JPEG decoding, checks and inference"),
    ],
    "PrefetchReply": [
        ("request_id", "uint64", False, ""),
        ("server_s", "double", False, ""),
    ],
}
# method -> (request, reply, comment)
METHODS: dict[str, tuple[str, str, str]] = {
    "Spec": ("SpecRequest", "PolicySpec", "what the policy needs and gives"),
    "Chunk": ("ChunkRequest", "ChunkReply", "one action chunk from T_o observation steps"),
    "Prefetch": ("ChunkRequest", "PrefetchReply", "encode steps a later chunk will use (no sampling)"),
}
PROTO_FILE = "policy_server.proto"


class MissingServeExtra(UserError, ImportError):
    """grpcio or protobuf is not installed."""


def import_grpc() -> ModuleType:
    try:
        import google.protobuf  # noqa: F401
        import grpc
    except ModuleNotFoundError as e:
        raise MissingServeExtra(
            f"the policy server and its client need grpcio and protobuf ({e.name} is not installed): "
            "pip install -e '.[serve]'  (or: pip install grpcio protobuf)"
        ) from e
    return grpc


def method_path(name: str) -> str:
    return f"/{PACKAGE}.{SERVICE}/{name}"


def render_proto() -> str:
    """``MESSAGES`` and ``METHODS`` as ``.proto`` text (what ``policy_server.proto`` holds)."""
    lines = [
        "// The panoptes policy server's messages (panoptes/serve/protocol.py declares them; keep in step).",
        'syntax = "proto3";',
        "",
        f"package {PACKAGE};",
        "",
    ]
    for name, fields in MESSAGES.items():
        lines.append(f"message {name} {{")
        for number, (field, kind, repeated, comment) in enumerate(fields, start=1):
            note = f"  // {comment}" if comment else ""
            lines.append(f"  {'repeated ' if repeated else ''}{kind} {field} = {number};{note}")
        lines += ["}", ""]
    lines.append(f"service {SERVICE} {{")
    for method, (request, reply, comment) in METHODS.items():
        lines.append(f"  rpc {method}({request}) returns ({reply});  // {comment}")
    lines.append("}")
    return "\n".join(lines) + "\n"


@cache
def messages() -> dict[str, Any]:
    """name -> protobuf message class, built from ``MESSAGES``."""
    import_grpc()
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    F = descriptor_pb2.FieldDescriptorProto
    scalars = {
        "uint32": F.TYPE_UINT32,
        "uint64": F.TYPE_UINT64,
        "string": F.TYPE_STRING,
        "bytes": F.TYPE_BYTES,
        "bool": F.TYPE_BOOL,
        "float": F.TYPE_FLOAT,
        "double": F.TYPE_DOUBLE,
    }
    file = descriptor_pb2.FileDescriptorProto(name=f"panoptes/serve/{PROTO_FILE}", package=PACKAGE, syntax="proto3")
    for name, fields in MESSAGES.items():
        message = file.message_type.add(name=name)
        for number, (field, kind, repeated, _) in enumerate(fields, start=1):
            f = message.field.add(name=field, number=number)
            f.label = F.LABEL_REPEATED if repeated else F.LABEL_OPTIONAL
            if kind in scalars:
                f.type = scalars[kind]
            else:
                f.type, f.type_name = F.TYPE_MESSAGE, f".{PACKAGE}.{kind}"
    pool = descriptor_pool.DescriptorPool()
    pool.Add(file)
    return {name: message_factory.GetMessageClass(pool.FindMessageTypeByName(f"{PACKAGE}.{name}")) for name in MESSAGES}
