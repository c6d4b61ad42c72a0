"""Files the package ships (checkpoints, config): where a ROS 2 install or the source tree has them."""
from __future__ import annotations

from pathlib import Path


def shipped_file(folder: str, name: str) -> Path:
    """``folder/name`` under the installed share/ where ROS 2 finds the package, else in the source
    tree; where the first of those would be when neither has it (for the error that follows)."""
    places = []
    try:
        from ament_index_python.packages import get_package_share_directory

        places.append(Path(get_package_share_directory("fastadapt_ros")) / folder / name)
    except (ImportError, LookupError, OSError):  # not installed in a sourced ROS 2 workspace
        pass
    places.append(Path(__file__).resolve().parents[1] / folder / name)
    return next((place for place in places if place.is_file()), places[0])
