"""Helpers that derive the custom-task MJCF models from the upstream dm_control suite XMLs.

The custom tasks only differ from upstream in a handful of attributes (floor sizes, one velocity
sensor), so instead of vendoring whole XML copies we patch the installed upstream files by element
name. Patching by name rather than by string replacement keeps working if upstream reformats a file.
"""

from __future__ import annotations

import functools
import importlib.resources
import xml.etree.ElementTree as ET
from collections.abc import Mapping

from dm_control.suite import common


def assets() -> dict[str, bytes]:
    """Return the shared suite assets (skybox, visual and material includes) the XMLs refer to."""
    return common.ASSETS


@functools.cache
def _patched(filename: str, geom_sizes: tuple[tuple[str, str], ...], subtreelinvel_body: str | None) -> bytes:
    root = ET.fromstring(common.read_model(filename))
    for name, size in geom_sizes:
        geom = root.find(f".//geom[@name='{name}']")
        if geom is None:
            raise ValueError(f"upstream {filename} has no geom named {name!r}")
        geom.set("size", size)
    if subtreelinvel_body is not None:
        sensor = root.find("sensor")
        if sensor is None:
            sensor = ET.SubElement(root, "sensor")
        sensor_name = f"{subtreelinvel_body}_subtreelinvel"
        # Recent dm_control versions already ship this sensor; adding it twice would fail to compile.
        if sensor.find(f"subtreelinvel[@name='{sensor_name}']") is None:
            ET.SubElement(sensor, "subtreelinvel", name=sensor_name, body=subtreelinvel_body)
    return ET.tostring(root)


def upstream_model(
    filename: str,
    geom_sizes: Mapping[str, str] | None = None,
    subtreelinvel_body: str | None = None,
) -> tuple[bytes, dict[str, bytes]]:
    """Load upstream suite XML `filename`, override geom sizes and optionally add a velocity sensor.

    Args:
        filename: Suite XML file name, e.g. ``'cheetah.xml'``.
        geom_sizes: Geom name -> new MJCF ``size`` attribute string.
        subtreelinvel_body: If given, ensure a ``<body>_subtreelinvel`` sensor on that body exists.

    Returns:
        ``(xml_bytes, assets)`` ready for ``Physics.from_xml_string``.
    """
    sizes = tuple(sorted((geom_sizes or {}).items()))
    return _patched(filename, sizes, subtreelinvel_body), assets()


def local_model(filename: str) -> tuple[bytes, dict[str, bytes]]:
    """Load an MJCF file shipped inside this package (it may include the shared suite assets)."""
    xml = importlib.resources.files(__package__).joinpath(filename).read_bytes()
    return xml, assets()
