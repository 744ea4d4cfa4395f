"""What several subcommands share: node parameters as NAME=VALUE, the object-set default, --meshes."""

from __future__ import annotations

import argparse


def node_param(text: str) -> tuple[str, object]:
    import yaml

    key, sep, value = text.partition(":=") if ":=" in text else text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"--param takes NAME=VALUE (a pose_node parameter), got {text!r}")
    parsed = yaml.safe_load(value) if value else ""
    if isinstance(parsed, str):  # YAML 1.1 reads 1e-3 as a string; ROS reads it as a double
        try:
            parsed = float(parsed)
        except ValueError:
            pass
    return key, parsed


def objects_arg(value: str | None) -> str:
    from ..resources import config_file

    return value or str(config_file("objects/demo.yaml"))


MESHES_HELP = "the directory of the object set's meshes, when the YAML names them by file name (docs/data.md)"
