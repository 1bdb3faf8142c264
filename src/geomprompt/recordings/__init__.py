"""Robot recordings in and out: ROS 1 ``.bag``, ROS 2 bag folders (``.db3`` / MCAP storage) and
``.mcap`` files (the ``[robot]`` extra: ``rosbags``, ``mcap``), and Rerun recordings (``[rerun]``).

* :class:`RecordingReader`: paired colour + metric depth frames (:mod:`.reader`, topics in
  :mod:`.topics`, pairing in :mod:`.pairing`, message decoding in :mod:`.decode`);
* :class:`RecordingWriter`: labels, overlay and route per frame as a ROS 2 MCAP (:mod:`.writer`);
* :class:`RerunWriter`: the same as a Rerun ``.rrd`` (:mod:`.rerun_out`);
* :func:`write_sequence_recordings`: a sequence folder as ROS 1 / ROS 2 bags (:mod:`.export`).
* RealSense-layout ROS 1 bags that librealsense plays back (:mod:`.realsense_out`); the rosbag2
  bag information of the ROS 2 outputs (:mod:`.rosbag2_info`).

See docs/recordings.md.
"""

from geomprompt.lazy import lazy_attributes

__all__ = [
    "RecordedFrame",
    "RecordingError",
    "RecordingOptions",
    "RecordingReader",
    "RecordingWriter",
    "RerunWriter",
    "is_recording",
    "write_sequence_recordings",
]

_WHERE = {
    "RecordedFrame": "reader",
    "RecordingOptions": "reader",
    "RecordingReader": "reader",
    "RecordingError": "bag",
    "is_recording": "bag",
    "RecordingWriter": "writer",
    "RerunWriter": "rerun_out",
    "write_sequence_recordings": "export",
}

__getattr__, __dir__ = lazy_attributes(__name__, _WHERE, __all__)
