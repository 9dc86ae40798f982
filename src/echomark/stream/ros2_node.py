"""A thin ROS 2 node for machines that have ROS 2 (rclpy): the live detector, published.

echomark does not depend on ROS: this module imports ``rclpy`` and the message packages only
when the node starts. On a ROS 2 Jazzy machine with ``vision_msgs`` and
``marine_acoustic_msgs`` installed::

    python -m echomark.stream.ros2_node --ros-args -p source:=tcp://192.168.1.20:5555 -p image_every:=10

It publishes what ``echomark stream --mcap`` logs, on the same topics and with the same
contents (:mod:`echomark.ros2.messages`): ``/echomark/landmarks``
(``vision_msgs/msg/Detection3DArray``), ``/echomark/echoes`` (``sensor_msgs/msg/PointCloud2``),
``/echomark/energyscape`` (``marine_acoustic_msgs/msg/ProjectedSonarImage``, every
``image_every`` frames) and the static transform ``ertis`` -> ``ertis_sonar`` on ``/tf_static``.
Parameters: ``source``, ``frame_words`` (163840), ``model`` ("" = the default bundle),
``image_every`` (0), ``image_encoding`` ("float32"), ``reconnect`` (true), ``temperature_c`` (20).

The conversion of echomark's message dicts into rclpy message objects (:func:`to_ros`) reads each
generated class's field types, so it is tested here without ROS on stand-in classes.
"""

from __future__ import annotations

import importlib
import re

import numpy as np

from ..errors import InputError
from ..ros2 import messages as m

_SEQUENCE = re.compile(r"^sequence<(.+?)(?:,\s*\d+)?>$")
_ARRAY = re.compile(r"^(.+?)\[(\d+)\]$")
_PRIMITIVES = {"boolean", "octet", "char", "float", "double", "long double", "int8", "uint8", "int16", "uint16",
               "int32", "uint32", "int64", "uint64", "string", "wstring"}


def _message_class(type_name: str, resolve):
    """``pkg/Type`` (rosidl's spelling in ``get_fields_and_field_types``) -> its class."""
    pkg, _, name = type_name.partition("/")
    return resolve(pkg, name)


def _import_class(pkg: str, name: str):
    return getattr(importlib.import_module(f"{pkg}.msg"), name)


def _value(type_str: str, value, resolve):
    seq = _SEQUENCE.match(type_str)
    arr = _ARRAY.match(type_str)
    inner = seq.group(1) if seq else arr.group(1) if arr else None
    if inner is not None:
        if inner in ("uint8", "octet") and isinstance(value, (bytes, bytearray)):
            return np.frombuffer(value, np.uint8).copy() if inner == "uint8" else bytes(value)
        if inner in _PRIMITIVES or inner.startswith("string"):
            return list(value)
        return [_fill(_message_class(inner, resolve)(), v, resolve) for v in value]
    if type_str in _PRIMITIVES or type_str.startswith(("string<", "wstring<")):
        return value
    return _fill(_message_class(type_str, resolve)(), value, resolve)


def _fill(obj, data: dict, resolve):
    fields = obj.get_fields_and_field_types()
    unknown = set(data) - set(fields)
    if unknown:
        raise InputError(f"{type(obj).__name__} has no field(s) {sorted(unknown)}",
                         "the installed message package differs from the definitions echomark ships")
    for name, type_str in fields.items():
        if name in data:
            setattr(obj, name, _value(type_str, data[name], resolve))
    return obj


def to_ros(type_name: str, data: dict, *, resolve=_import_class):
    """An rclpy message object of ``type_name`` (``"vision_msgs/msg/Detection3DArray"``) filled from
    one of :mod:`echomark.ros2.messages`' dicts. ``resolve(pkg, name)`` gives a message class
    (default: import it from the installed ROS 2 package)."""
    pkg, _, name = type_name.replace("/msg/", "/").partition("/")
    return _fill(resolve(pkg, name)(), data, resolve)


def main(argv=None) -> int:  # pragma: no cover - needs a ROS 2 install
    try:
        import rclpy
        from rclpy.node import Node
        from rclpy.qos import DurabilityPolicy, QoSProfile
    except ImportError:
        raise SystemExit("echomark.stream.ros2_node needs ROS 2 (rclpy); without ROS use `echomark stream --mcap`")
    from ..detect import Detector
    from .live import LiveDetector
    from .sources import open_source

    rclpy.init(args=argv)
    node = Node("echomark")
    params = {"source": "tcp://127.0.0.1:5600", "frame_words": 163840, "model": "", "image_every": 0,
              "image_encoding": "float32", "reconnect": True, "temperature_c": 20.0}
    p = {k: node.declare_parameter(k, v).value for k, v in params.items()}
    pubs = {t: node.create_publisher(_import_class(*t.replace("/msg/", "/").split("/")), topic, 10)
            for t, topic in ((m.DETECTIONS_TYPE, "/echomark/landmarks"), (m.ECHOES_TYPE, "/echomark/echoes"),
                             (m.ENERGYSCAPE_TYPE, "/echomark/energyscape"))}
    latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    tf = node.create_publisher(_import_class("tf2_msgs", "TFMessage"), "/tf_static", latched)
    import time

    tf.publish(to_ros(m.TF_TYPE, m.static_transform_message(time.time())))
    count = [0]

    def publish(arrival, res, found):
        pubs[m.DETECTIONS_TYPE].publish(to_ros(m.DETECTIONS_TYPE, m.detections_message(
            found, stamp_s=arrival.stamp_s, frame_index=arrival.index)))
        pubs[m.ECHOES_TYPE].publish(to_ros(m.ECHOES_TYPE, m.echoes_message(res.echoes, stamp_s=arrival.stamp_s)))
        if p["image_every"] and count[0] % p["image_every"] == 0:
            pubs[m.ENERGYSCAPE_TYPE].publish(to_ros(m.ENERGYSCAPE_TYPE, m.energyscape_message(
                res, stamp_s=arrival.stamp_s, encoding=p["image_encoding"])))
        count[0] += 1

    live = LiveDetector(Detector(p["model"] or None), temperature_c=p["temperature_c"], on_result=publish)
    try:
        stats = live.run(open_source(p["source"]), frame_words=p["frame_words"], reconnect=p["reconnect"])
        node.get_logger().info(f"stream ended: {stats.to_dict()}")
    finally:
        node.destroy_node()
        rclpy.shutdown()
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
