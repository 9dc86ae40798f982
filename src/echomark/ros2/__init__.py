"""ROS 2 messages and MCAP logs of echomark's results, without a ROS install.

- :mod:`echomark.ros2.messages`: landmarks, echo candidates, the energyscape and raw frames as
  ``vision_msgs``, ``sensor_msgs``, ``marine_acoustic_msgs`` and ``echomark_msgs`` messages.
- :mod:`echomark.ros2.mcap_log`: :class:`McapLog` writes them to an MCAP file (flushed every
  second); logs with raw frames are read back by :func:`recordings_from_mcap`, damaged ones too.
- :mod:`echomark.ros2.repair`: :func:`repair_mcap` rewrites a killed or cut log as a whole one.

The ``.msg`` definitions of ``vision_msgs`` (4.1), ``marine_acoustic_msgs`` (2.0) and
``echomark_msgs`` ship in ``echomark/ros2/msg``.
"""

from .mcap_log import TOPICS, DamagedLogWarning, McapLog, RawFrame, read_raw_frames, recordings_from_mcap
from .repair import repair_mcap

__all__ = ["TOPICS", "DamagedLogWarning", "McapLog", "RawFrame", "read_raw_frames", "recordings_from_mcap",
           "repair_mcap"]
