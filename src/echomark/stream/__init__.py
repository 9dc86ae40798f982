"""The live sensor: frames off a link (TCP, serial, a file, stdin), detected in real time.

- :mod:`echomark.stream.framing`: :class:`FrameParser` finds the sensor's serial frames in a
  byte stream, resynchronises after damage and counts what was lost;
- :mod:`echomark.stream.sources`: where the bytes come from (``open_source``);
- :mod:`echomark.stream.runner`: :func:`run_stream`, a reading thread and a bounded queue that
  drops (and counts) the oldest frame when processing falls behind;
- :mod:`echomark.stream.live`: :class:`LiveDetector` and :func:`stream`: detection, JSON lines,
  the MCAP log (:mod:`echomark.ros2`);
- :mod:`echomark.stream.sensor_sim`: :class:`SensorSimulator`, a simulated eRTIS on a TCP port.
"""

from .framing import Frame, FrameParser, FramingStats
from .live import LiveDetector, stream
from .runner import StreamStats, run_stream
from .sensor_sim import FaultPlan, FramePool, SensorSimulator, render_pool

__all__ = ["FaultPlan", "Frame", "FrameParser", "FramePool", "FramingStats", "LiveDetector", "SensorSimulator",
           "StreamStats", "render_pool", "run_stream", "stream"]
