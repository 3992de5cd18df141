"""nuScenes attributes of predicted boxes, as OpenPCDet's nuScenes export gives them
(pcdet/datasets/nuscenes/nuscenes_utils.py): from the predicted speed, moving above 0.2 m/s,
vehicles "vehicle.moving" and two-wheelers "cycle.with_rider"; below it pedestrians
"pedestrian.standing" and buses "vehicle.stopped"; otherwise each class's most frequent
attribute in nuScenes' training annotations (the counts OpenPCDet and CenterPoint ship).
Barriers and traffic cones have none (the devkit does not score theirs). The embedded cyclist
follows the bicycle.
"""
from __future__ import annotations

import numpy as np

MOVING_SPEED = 0.2
_VEHICLES = ("car", "construction_vehicle", "bus", "truck", "trailer")
_TWO_WHEELERS = ("bicycle", "motorcycle", "cyclist")
# the most frequent attribute of each class in nuScenes' training annotations
DEFAULT = {"car": "vehicle.parked", "truck": "vehicle.parked", "construction_vehicle": "vehicle.parked",
           "trailer": "vehicle.parked", "bus": "vehicle.moving", "bicycle": "cycle.without_rider",
           "motorcycle": "cycle.without_rider", "cyclist": "cycle.without_rider", "pedestrian": "pedestrian.moving",
           "barrier": "", "traffic_cone": ""}


def predicted_attribute(name: str, velocity) -> str:
    """The attribute of one predicted box of class `name` with velocity (vx, vy) in m/s."""
    v = np.asarray(velocity, np.float64)
    speed = float(np.hypot(*v)) if np.isfinite(v).all() else 0.0
    if speed > MOVING_SPEED:
        if name in _VEHICLES:
            return "vehicle.moving"
        if name in _TWO_WHEELERS:
            return "cycle.with_rider"
    elif name == "pedestrian":
        return "pedestrian.standing"
    elif name == "bus":
        return "vehicle.stopped"
    return DEFAULT.get(name, "")
