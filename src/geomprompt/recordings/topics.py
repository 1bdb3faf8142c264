"""Which topics of a recording hold the colour, the depth and the camera info.

A topic named by a flag must exist with an image (or camera-info) type. Left out, a topic is
found when exactly one fits: image topics are told apart by their first message's encoding
(colour: 8-bit colour/grey encodings or JPEG; depth: ``16UC1``, ``mono16``, ``32FC1`` or a
16-bit PNG), and by name when encodings do not decide (``color``/``rgb`` vs ``depth``; the
librealsense layout ``/device_0/sensor_*/Color_0/image/data[/compressed]`` and
``.../Depth_0/image/data[/compressedDepth]``; ``aligned_depth_to_color`` preferred over the raw
depth). Otherwise the error lists the image topics with their encodings and message counts. The
CameraInfo is the one next to the colour topic (for librealsense's layout: under the colour
stream, ``.../Color_0/info/camera_info`` or ``.../Color_0/image/camera_info``).
"""

from __future__ import annotations

from dataclasses import dataclass

from geomprompt.recordings.bag import Recording, RecordingError, TopicInfo
from geomprompt.recordings.decode import DEPTH_ENCODINGS, colour_encodings, image_encoding
from geomprompt.recordings.realsense import IMAGE_TOPIC, stream_prefix

__all__ = ["IMAGE_TYPES", "INFO_TYPE", "Topics", "find_topics"]

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
INFO_TYPE = "sensor_msgs/msg/CameraInfo"


@dataclass
class Topics:
    """The topics to read: ``depth`` / ``info`` ``None`` when the recording has none."""

    color: TopicInfo
    depth: TopicInfo | None
    info: TopicInfo | None
    encodings: dict[str, str]


def _first_encodings(rec: Recording, images: list[TopicInfo]) -> dict[str, str]:
    """The encoding of each image topic's first message (``?`` when it has none)."""
    out = {t.topic: "?" for t in images}
    want = set(out)
    for m in rec.messages([t.topic for t in images]):
        if m.topic in want:
            out[m.topic] = image_encoding(m.decode())
            want.discard(m.topic)
        if not want:
            break
    return out


def _is_depth(topic: TopicInfo, enc: str) -> bool | None:
    """True / False when the encoding or the name tells, else ``None``."""
    e = enc.lower()
    if e in DEPTH_ENCODINGS or "compresseddepth" in e:
        return True
    if e in ("rgb8", "bgr8", "rgba8", "bgra8", "jpeg", "jpg") or e.startswith(
        ("bgr8;", "rgb8;", "bayer_")
    ):
        return False
    m = IMAGE_TOPIC.match(topic.topic)
    if m:
        return m.group(2) == "Depth"
    name = topic.topic.lower()
    if "depth" in name:
        return True
    return False if ("color" in name or "colour" in name or "rgb" in name) else None


def _listing(images: list[TopicInfo], enc: dict[str, str]) -> str:
    if not images:
        return "it has no sensor_msgs/Image or CompressedImage topic"
    return "its image topics: " + "; ".join(
        f"{t.topic} ({enc.get(t.topic, '?')}, {t.count} messages)" for t in images
    )


def _info_listing(infos: list[TopicInfo]) -> str:
    if not infos:
        return "it has no sensor_msgs/CameraInfo topic (leave --camera-info-topic out)"
    return "its CameraInfo topics: " + "; ".join(f"{t.topic} ({t.count} messages)" for t in infos)


def _no_colour(images: list[TopicInfo], enc: dict[str, str], listing: str) -> str:
    """The error when no topic is found as colour: image topics of an encoding that cannot be
    read are named as such (naming them with --color-topic would not help)."""
    known = {*colour_encodings(), *DEPTH_ENCODINGS, "jpeg", "jpg", "png", "?"}
    odd = [t for t in images if enc[t.topic].lower().split(";")[0].strip() not in known
           and "compressed" not in enc[t.topic].lower()]  # fmt: skip
    if odd:
        names = ", ".join(f"{t.topic} ({enc[t.topic]})" for t in odd)
        return (
            f"no colour image topic found: {names} is in an encoding that is not supported for "
            f"colour (supported: {', '.join(colour_encodings())}); {listing}"
        )
    return f"no colour image topic found: name it with --color-topic; {listing}"


def _named(name: str, topics: list[TopicInfo], types: tuple[str, ...], flag: str,
           listing: str) -> TopicInfo:  # fmt: skip
    hit = [t for t in topics if t.topic == name]
    if not hit:
        raise RecordingError(f"{flag} {name}: no such topic in the recording; {listing}")
    if hit[0].msgtype not in types:
        raise RecordingError(f"{flag} {name} is a {hit[0].msgtype}, expected {' or '.join(types)}")
    return hit[0]


def _pick(cands: list[TopicInfo], what: str, flag: str, listing: str) -> TopicInfo | None:
    if len(cands) == 1:
        return cands[0]
    if not cands:
        return None
    aligned = [t for t in cands if "aligned" in t.topic]
    if what == "depth" and len(aligned) == 1:
        return aligned[0]
    raise RecordingError(
        f"the recording has {len(cands)} {what} topics: name one with {flag}; {listing}"
    )


def find_topics(
    rec: Recording, color: str | None, depth: str | None, info: str | None, use_depth: bool = True
) -> Topics:
    """The colour, depth and camera-info topics (named by the flags or found); ``use_depth``
    False (``--no-depth``-like callers) skips the depth search."""
    topics = rec.topics
    images = [t for t in topics if t.msgtype in IMAGE_TYPES]
    if not images and rec.notes:  # a cut or damaged file: nothing whole before the damage
        raise RecordingError(
            f"{rec.path} is cut short or damaged ({rec.notes[0]}): no whole image message lies "
            "before the damage; record it again or give a complete copy"
        )
    enc = _first_encodings(rec, images)
    listing = _listing(images, enc)
    kinds = {t.topic: _is_depth(t, enc[t.topic]) for t in images}
    if color is not None:
        c = _named(color, topics, IMAGE_TYPES, "--color-topic", listing)
    else:
        found = _pick([t for t in images if kinds[t.topic] is False], "colour", "--color-topic",
                      listing)  # fmt: skip
        if found is None:
            raise RecordingError(_no_colour(images, enc, listing))
        c = found
    d: TopicInfo | None = None
    if depth is not None:
        d = _named(depth, topics, IMAGE_TYPES, "--depth-topic", listing)
        if d.topic == c.topic:
            raise RecordingError(
                f"--depth-topic {depth} is also the colour topic: name the depth image topic "
                f"with --depth-topic (and the colour one with --color-topic); {listing}"
            )
    elif use_depth:
        d = _pick([t for t in images if kinds[t.topic] and t.topic != c.topic], "depth",
                  "--depth-topic", listing)  # fmt: skip
    infos = [t for t in topics if t.msgtype == INFO_TYPE]
    if info is not None:
        i = _named(info, topics, (INFO_TYPE,), "--camera-info-topic", _info_listing(infos))
    else:
        near = [t for t in infos if t.topic.rsplit("/", 1)[0] == c.topic.rsplit("/", 1)[0]]
        stream = stream_prefix(c.topic)
        near = near or [t for t in infos if stream and t.topic.startswith(stream)]
        i = near[0] if len(near) == 1 else (infos[0] if len(infos) == 1 else None)
    return Topics(c, d, i, enc)
