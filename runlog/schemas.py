"""Full ``ros2msg`` message definitions, concatenated exactly as rosbag2 writes them.

rosbag2 (``rosbag2_cpp::LocalMessageDefinitionSource``) stores, per type, the type's own
``.msg`` text followed, for each dependency not yet written (depth first; a type's
dependencies in sorted order), by a line ``"=" * 80``, a line ``MSG: pkg/Type`` and that
type's ``.msg`` text. Dependencies are the field types found by the same regular expression
rosbag2 uses; a type without a package belongs to the package of the file it appears in.

The ``.msg`` files are the ones the installed ROS wheels ship in ``<prefix>/share/<pkg>/msg``
(found through the ament index, falling back to ``sys.prefix``). Results are cached.
"""

from __future__ import annotations

import functools
import json
import os
import re
import sys
from pathlib import Path

DELIMITER = "=" * 80 + "\n"

# rosbag2's MSG_FIELD_TYPE_REGEX: the first word of a line (optionally with an array suffix).
_FIELD_TYPE = re.compile(r"(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+")
_PRIMITIVES = frozenset(
    {"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16", "int32", "uint32",
     "int64", "uint64", "string"}
)
_MAX_DEPTH = 50


def _split_type(msgtype: str) -> tuple[str, str, str]:
    """``pkg/msg/Type`` or ``pkg/Type`` -> (pkg, "msg", Type)."""
    parts = msgtype.split("/")
    if len(parts) == 2:
        return parts[0], "msg", parts[1]
    if len(parts) == 3:
        return parts[0], parts[1], parts[2]
    raise ValueError(f"message type must look like 'pkg/msg/Type', got {msgtype!r}")


def _share_dirs(package: str) -> list[Path]:
    dirs: list[Path] = []
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory

        try:
            dirs.append(Path(get_package_share_directory(package)))
        except (PackageNotFoundError, LookupError, ValueError, OSError):
            pass
    except ImportError:
        pass
    for prefix in [*os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep), sys.prefix]:
        if prefix:
            dirs.append(Path(prefix) / "share" / package)
    return dirs


@functools.cache
def msg_file(msgtype: str) -> Path:
    """Path of the installed ``.msg`` file of a type; ``ValueError`` if it is not installed."""
    package, namespace, name = _split_type(msgtype)
    for share in _share_dirs(package):
        path = share / namespace / f"{name}.msg"
        if path.is_file():
            return path
    raise ValueError(f"no .msg definition found for {msgtype!r} (looked in the ament index and {sys.prefix}/share)")


@functools.cache
def _msg_text(msgtype: str) -> str:
    return msg_file(msgtype).read_text()


def _dependencies(text: str, package: str) -> list[str]:
    deps = set()
    for match in _FIELD_TYPE.finditer(text):
        typ = match.group(1)
        if typ in _PRIMITIVES:
            continue
        deps.add(typ if "/" in typ else f"{package}/{typ}")
    return sorted(deps)  # std::set<std::string> order


@functools.cache
def message_definition(msgtype: str) -> str:
    """The complete ``ros2msg`` definition of ``msgtype`` (e.g. ``"sensor_msgs/msg/JointState"``)."""
    seen: set[str] = set()

    def append(typ: str, depth: int) -> str:
        if depth <= 0:
            raise ValueError(f"reached max recursion depth resolving the definition of {msgtype}")
        text = _msg_text(typ)
        package = _split_type(typ)[0]
        out = text
        for dep in _dependencies(text, package):
            if dep not in seen:
                seen.add(dep)
                out += "\n" + DELIMITER + f"MSG: {dep}\n" + append(dep, depth - 1)
        return out

    return append(msgtype, _MAX_DEPTH)


@functools.cache
def type_hash(msgtype: str) -> str:
    """The RIHS01 type-description hash rosidl generated for the type ('' if not available).

    rosbag2 (Jazzy) records it in each channel's ``topic_type_hash`` metadata entry.
    """
    path = msg_file(msgtype).with_suffix(".json")
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return ""
    for entry in data.get("type_hashes", []):
        if entry.get("type_name") == msgtype:
            return str(entry.get("hash_string", ""))
    return ""
