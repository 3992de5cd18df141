"""Class list of the embedded procedural scenes.

Index 0 is the ignore class (unlabeled); nothing the generator hits carries it, but the
corruptions and the loaders use it for added / unknown points.
"""
import numpy as np

CLASS_NAMES = (
    "unlabeled",      # 0, ignored in training and metrics
    "road",           # 1 (lane markings included)
    "sidewalk",       # 2
    "terrain",        # 3
    "building",       # 4
    "vegetation",     # 5 (trunks and crowns)
    "pole",           # 6 (sign posts included)
    "traffic_sign",   # 7
    "car",            # 8
    "truck",          # 9
    "pedestrian",     # 10
    "cyclist",        # 11 (rider and bicycle)
)
NUM_CLASSES = len(CLASS_NAMES)
IGNORE_INDEX = 0
ROAD, SIDEWALK, TERRAIN, BUILDING, VEGETATION, POLE, SIGN, CAR, TRUCK, PEDESTRIAN, CYCLIST = range(1, 12)
THING_CLASSES = (CAR, TRUCK, PEDESTRIAN, CYCLIST)
VEHICLE_CLASSES = (CAR, TRUCK, CYCLIST)

# nuScenes attribute of an embedded object from its speed (a simulated annotation, as the
# scenes have no stopped-in-traffic or parked distinction): vehicles moving above 0.2 m/s
# (the devkit's and OpenPCDet's threshold) else parked; pedestrians moving or standing;
# cyclists always carry their rider.
MOVING_SPEED = 0.2


def simulated_attribute(cls: int, speed: float) -> str:
    moving = speed > MOVING_SPEED
    if cls in (CAR, TRUCK):
        return "vehicle.moving" if moving else "vehicle.parked"
    if cls == PEDESTRIAN:
        return "pedestrian.moving" if moving else "pedestrian.standing"
    if cls == CYCLIST:
        return "cycle.with_rider"
    return ""


# LiDAR reflectivity per class, before incidence and noise (retro-reflective signs, bright
# markings, dark asphalt: the contrasts real intensity channels show).
REFLECTIVITY = np.array([0.0, 0.12, 0.22, 0.28, 0.35, 0.30, 0.45, 0.95, 0.50, 0.55, 0.25, 0.30], np.float32)

# Colours for pictures (BEV by label), RGB.
PALETTE = np.array([
    [0, 0, 0], [128, 64, 128], [244, 35, 232], [152, 251, 152], [70, 70, 70], [107, 142, 35],
    [153, 153, 153], [220, 220, 0], [0, 0, 142], [0, 0, 70], [220, 20, 60], [119, 11, 32],
], np.uint8)
