"""The README's Parameters tables name every parameter the nodes declare, and nothing else."""

from __future__ import annotations

import re
from pathlib import Path

from gpcleg_ros.nodes import common
from gpcleg_ros.nodes.controller_params import MOTOR_FIELDS
from gpcleg_ros.parameters import RCLPY_PARAMETERS

README = Path(__file__).resolve().parents[1] / "README.md"


def _listed_names() -> set[str]:
    text = README.read_text(encoding="utf-8")
    section = text[text.index("## Parameters"):text.index("## Build with colcon")]
    names: set[str] = set()
    for line in section.splitlines():
        if line.startswith("| `"):
            names.update(re.findall(r"`([^`]+)`", line.split("|")[1]))
    return names


def test_parameter_tables_name_every_declared_parameter() -> None:
    listed = _listed_names()
    prefixes = tuple(n[:-1] for n in listed if n.endswith("*"))  # "hip_motor.*"
    declared = set(common.package_parameter_names()) - RCLPY_PARAMETERS
    missing = sorted(n for n in declared if n not in listed and not n.startswith(prefixes))
    assert missing == [], f"declared but not in the README's tables: {missing}"
    # the motor rows list their fields by suffix (`hip_motor.*`: `gear_ratio`, ...)
    unknown = sorted(n for n in listed - declared
                     if not n.endswith("*") and n not in MOTOR_FIELDS)
    assert unknown == [], f"in the README's tables but declared by no node: {unknown}"
