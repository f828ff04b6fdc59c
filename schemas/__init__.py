"""Message schemas: graspbag's own JSON Schemas (the ``*.json`` files here) and Foxglove's protobuf ones.

Installed as ``graspbag.schemas`` (mapped from the top-level ``schemas/`` folder).
"""

from __future__ import annotations

import json
from functools import cache
from importlib import resources
from typing import Any

from google.protobuf.descriptor import FileDescriptor
from google.protobuf.descriptor_pb2 import FileDescriptorSet


@cache
def json_schema(name: str) -> dict[str, Any]:
    """A JSON Schema shipped in ``schemas/`` (e.g. ``cornell_label``)."""
    text = resources.files("graspbag.schemas").joinpath(f"{name}.json").read_text("utf-8")
    schema: dict[str, Any] = json.loads(text)
    return schema


@cache
def json_schema_bytes(name: str) -> bytes:
    return json.dumps(json_schema(name), sort_keys=True, separators=(",", ":")).encode()


@cache
def protobuf_schema(message_type: Any) -> bytes:
    """The serialized ``FileDescriptorSet`` of a protobuf message type with all its dependencies."""
    out = FileDescriptorSet()
    seen: set[str] = set()

    def add(fd: FileDescriptor) -> None:
        if fd.name in seen:
            return
        seen.add(fd.name)
        for dep in fd.dependencies:
            add(dep)
        fd.CopyToProto(out.file.add())

    add(message_type.DESCRIPTOR.file)
    return out.SerializeToString()
