"""ROS message definitions and names: the full ``ros1msg`` / ``ros2msg`` text a channel carries (never an
empty schema: the viewer refuses one), and the two spellings of a type name."""

from __future__ import annotations

import functools
from typing import Any


def ros1_name(msgtype: str) -> str:
    """``sensor_msgs/msg/Image`` → ``sensor_msgs/Image`` (ROS 1 names have no interface kind)."""
    parts = msgtype.split("/")
    return f"{parts[0]}/{parts[2]}" if len(parts) == 3 and parts[1] == "msg" else msgtype


def ros2_name(msgtype: str) -> str:
    """``sensor_msgs/Image`` → ``sensor_msgs/msg/Image`` (how rosbags' type stores name types)."""
    parts = msgtype.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else msgtype


def definition_from(typestore: Any, msgtype: str, schema_encoding: str) -> bytes:
    """The full ``ros1msg`` / ``ros2msg`` text of ``msgtype`` with its dependencies (the form rosbag
    and rosbag2's MCAP storage write), from ``typestore`` or the default one; empty when unknown."""
    version = 1 if schema_encoding == "ros1msg" else 2
    if typestore is not None:
        try:
            text, _ = typestore.generate_msgdef(ros2_name(msgtype), ros_version=version)
            return str(text).encode()
        except Exception:
            pass
    return default_definition(msgtype, schema_encoding)


@functools.cache
def default_definition(msgtype: str, schema_encoding: str) -> bytes:
    """The definition in the default type store (ROS 1 Noetic or ROS 2 Humble); empty when unknown."""
    from rosbags.typesys import Stores, get_typestore

    version = 1 if schema_encoding == "ros1msg" else 2
    store = get_typestore(Stores.ROS1_NOETIC if version == 1 else Stores.ROS2_HUMBLE)
    try:
        text, _ = store.generate_msgdef(ros2_name(msgtype), ros_version=version)
    except Exception:
        return b""
    return str(text).encode()
