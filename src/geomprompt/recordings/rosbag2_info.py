"""The rosbag2 bag information of a recording this package writes: ``metadata.yaml`` and the
``rosbag2`` metadata record of its MCAP file, as rosbag2's own MCAP storage writes them.

The fields are those rosbag2's reader requires for the version written (rosbag2_storage's
``yaml.hpp``, ``convert<BagMetadata>::decode``): version 8, which Humble's reader (it reads
``offered_qos_profiles`` as a YAML string up to version 8) and Jazzy's and later (version 7
adds ``type_description_hash``, 8 ``ros_distro``; 6 ``custom_data``) all read. Each channel of
the MCAP carries ``offered_qos_profiles`` and ``topic_type_hash`` in its metadata, as
rosbag2's MCAP storage writes them and reads them back for a bare ``.mcap``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

__all__ = ["ROS_DISTRO", "VERSION", "TopicRecord", "bag_information", "offered_qos"]

#: The metadata version written.
VERSION = 8
#: The distribution whose message definitions the schemas are (rosbags' Humble typestore; the
#: definitions of ``sensor_msgs/Image`` and ``std_msgs/String`` are unchanged since).
ROS_DISTRO = "humble"

# rmw's RMW_DURATION_INFINITE, as rosbag2 writes an unset deadline, lifespan or lease.
_INFINITE = {"sec": 9223372036, "nsec": 854775807}
# rmw_qos_*_policy_t values, written as integers up to version 8.
_KEEP_LAST, _RELIABLE, _TRANSIENT_LOCAL, _VOLATILE, _AUTOMATIC = 1, 1, 1, 2, 1


def offered_qos(latched: bool) -> str:
    """The offered QoS profiles of a topic, serialised as rosbag2 writes them up to version 8
    (a YAML string holding a list of profiles with the policies as integers): reliable, keep
    last 10; ``latched``: transient local (a late subscriber still gets the one message),
    else volatile."""
    import yaml

    profile = {
        "history": _KEEP_LAST, "depth": 10, "reliability": _RELIABLE,
        "durability": _TRANSIENT_LOCAL if latched else _VOLATILE,
        "deadline": dict(_INFINITE), "lifespan": dict(_INFINITE), "liveliness": _AUTOMATIC,
        "liveliness_lease_duration": dict(_INFINITE), "avoid_ros_namespace_conventions": False,
    }  # fmt: skip
    return yaml.safe_dump([profile], sort_keys=False).strip()


@dataclass
class TopicRecord:
    """One topic of the bag: name, ROS 2 type, the type's RIHS01 hash, offered QoS (serialised
    by :func:`offered_qos`) and its message count."""

    name: str
    msgtype: str
    type_hash: str
    qos: str
    count: int


def bag_information(
    file_name: str, topics: list[TopicRecord], start_ns: int, end_ns: int, custom: dict[str, str]
) -> dict[str, Any]:
    """The ``rosbag2_bagfile_information`` mapping of a one-file MCAP bag (the content of
    ``metadata.yaml`` under that key; the MCAP's ``rosbag2`` record holds it as YAML)."""
    count = sum(t.count for t in topics)

    def span() -> dict[str, int]:  # a new mapping at each place: no YAML aliases
        return {"nanoseconds": max(0, end_ns - start_ns)}

    def start() -> dict[str, int]:
        return {"nanoseconds_since_epoch": start_ns}

    return {
        "version": VERSION,
        "storage_identifier": "mcap",
        "duration": span(),
        "starting_time": start(),
        "message_count": count,
        "topics_with_message_count": [
            {
                "topic_metadata": {
                    "name": t.name,
                    "type": t.msgtype,
                    "serialization_format": "cdr",
                    "offered_qos_profiles": t.qos,
                    "type_description_hash": t.type_hash,
                },
                "message_count": t.count,
            }
            for t in topics
        ],  # fmt: skip
        "compression_format": "",
        "compression_mode": "",
        "relative_file_paths": [file_name],
        "files": [
            {
                "path": file_name,
                "starting_time": start(),
                "duration": span(),
                "message_count": count,
            }
        ],  # fmt: skip
        "custom_data": dict(custom),
        "ros_distro": ROS_DISTRO,
    }
