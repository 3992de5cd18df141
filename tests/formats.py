"""Writers of tiny datasets in the real on-disk formats (the datasets' own documentation:
nuScenes' schema, semantic-kitti-api's layout, Waymo Open Dataset v2's parquet components), from
embedded frames.

Only the tests use these: each writes what the dataset's own tools would, so the readers are
tested against the format, and a frame written out reads back as the same frame.
"""
from __future__ import annotations

import json
import uuid
from pathlib import Path

import cv2
import numpy as np

from largead_jax.data.readers.common import matrix_quaternion, transform

# embedded class -> a raw id of each dataset
TO_NUSC_RAW = {0: 0, 1: 24, 2: 26, 3: 27, 4: 28, 5: 30, 6: 28, 7: 28, 8: 17, 9: 23, 10: 2, 11: 14}
TO_KITTI_RAW = {0: 0, 1: 40, 2: 48, 3: 72, 4: 50, 5: 70, 6: 80, 7: 81, 8: 10, 9: 18, 10: 30, 11: 31}
TO_WAYMO = {0: 0, 1: 18, 2: 22, 3: 20, 4: 14, 5: 15, 6: 10, 7: 8, 8: 1, 9: 2, 10: 7, 11: 6}
# the LIDAR_TOP calibration of nuScenes' n015 vehicle
NUSC_LIDAR_T = [0.943713, 0.0, 1.84023]
NUSC_LIDAR_Q = [0.70780, -0.00649, 0.01065, -0.70631]


# the devkit's eight attribute names (attribute.json)
NUSC_ATTRIBUTES = ("vehicle.moving", "vehicle.stopped", "vehicle.parked", "cycle.with_rider", "cycle.without_rider",
                   "pedestrian.sitting_lying_down", "pedestrian.standing", "pedestrian.moving")


def _tok():
    return uuid.uuid4().hex


def _pose_rec(T):
    return {"translation": T[:3, 3].tolist(), "rotation": matrix_quaternion(T[:3, :3]).tolist()}


def _map(lut: dict, labels):
    return np.vectorize(lut.get)(labels)


# category.json names in the order of their lidarseg "index" (the devkit's v1.0 taxonomy)
NUSC_CATEGORIES = ("noise", "animal", "human.pedestrian.adult", "human.pedestrian.child",
                   "human.pedestrian.construction_worker", "human.pedestrian.personal_mobility",
                   "human.pedestrian.police_officer", "human.pedestrian.stroller", "human.pedestrian.wheelchair",
                   "movable_object.barrier", "movable_object.debris", "movable_object.pushable_pullable",
                   "movable_object.trafficcone", "static_object.bicycle_rack", "vehicle.bicycle", "vehicle.bus.bendy",
                   "vehicle.bus.rigid", "vehicle.car", "vehicle.construction", "vehicle.emergency.ambulance",
                   "vehicle.emergency.police", "vehicle.motorcycle", "vehicle.trailer", "vehicle.truck",
                   "flat.driveable_surface", "flat.other", "flat.sidewalk", "flat.terrain", "static.manmade",
                   "static.other", "static.vegetation", "vehicle.ego")


def _annotate(T, last_ann, scene, sample_tok, f, b):
    """One sample_annotation (global box pose, size w l h, instance chain) for box b of frame f."""
    bx = f.boxes
    key = (scene, int(bx.instance[b]))
    if key not in last_ann:
        cat = next(c["token"] for c in T["category"] if c["index"] == TO_NUSC_RAW[int(bx.cls[b])])
        T["instance"].append({"token": _tok(), "category_token": cat, "nbr_annotations": 0,
                              "first_annotation_token": "", "last_annotation_token": ""})
        last_ann[key] = {"instance_token": T["instance"][-1]["token"], "token": ""}
    c, s = np.cos(bx.yaw[b]), np.sin(bx.yaw[b])
    box = np.eye(4)
    box[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    box[:3, 3] = bx.center[b]
    prev = last_ann[key]
    rec = {"token": _tok(), "sample_token": sample_tok, "instance_token": prev["instance_token"],
           "visibility_token": "4", **_pose_rec(f.pose @ box), "size": bx.size[b].tolist(),
           "attribute_tokens": [a["token"] for a in T["attribute"] if a["name"] == bx.attribute[b]],
           "prev": prev["token"], "next": "", "num_lidar_pts": int((f.instances == bx.instance[b]).sum()),
           "num_radar_pts": 0}
    if prev["token"]:
        prev["next"] = rec["token"]
    inst = next(i for i in T["instance"] if i["token"] == rec["instance_token"])
    inst["first_annotation_token"] = inst["first_annotation_token"] or rec["token"]
    inst["last_annotation_token"], inst["nbr_annotations"] = rec["token"], inst["nbr_annotations"] + 1
    T["sample_annotation"].append(rec)
    last_ann[key] = rec


def write_nuscenes(root, scenes: dict, version="v1.0-mini", camera_motion=0.3) -> dict:
    """scenes: scene name -> list of Frames (6 cameras each, SLidR order). Returns the tokens.
    The camera's ego pose differs from the lidar's by `camera_motion` m (a moving car), so the
    four-transform chain is exercised; the camera calibration is solved so that it reproduces
    each frame's T_cam_lidar."""
    root = Path(root)
    tdir = root / version
    tdir.mkdir(parents=True, exist_ok=True)
    T = {n: [] for n in ("sample", "sample_data", "calibrated_sensor", "ego_pose", "sensor", "scene", "log",
                         "category", "attribute", "visibility", "instance", "sample_annotation", "map", "lidarseg",
                         "panoptic")}
    sensors = {}

    def sensor(channel, modality):
        if channel not in sensors:
            sensors[channel] = _tok()
            T["sensor"].append({"token": sensors[channel], "channel": channel, "modality": modality})
        return sensors[channel]

    log = _tok()
    T["log"].append({"token": log, "logfile": "n015-fixture", "vehicle": "n015", "date_captured": "2018-07-24",
                     "location": "singapore-onenorth"})
    T["map"].append({"token": _tok(), "log_tokens": [log], "category": "semantic_prior", "filename": "maps/fixture.png"})
    T["category"] = [{"token": _tok(), "name": name, "description": "", "index": i} for i, name in enumerate(NUSC_CATEGORIES)]
    T["attribute"] = [{"token": _tok(), "name": name, "description": ""} for name in NUSC_ATTRIBUTES]
    last_ann = {}  # (scene, instance id) -> the instance's latest sample_annotation record
    lidar_cs = transform(NUSC_LIDAR_T, NUSC_LIDAR_Q)
    lidar_cs_tok = _tok()
    T["calibrated_sensor"].append({"token": lidar_cs_tok, "sensor_token": sensor("LIDAR_TOP", "lidar"),
                                   "translation": NUSC_LIDAR_T, "rotation": NUSC_LIDAR_Q, "camera_intrinsic": []})
    tokens = {}
    for n_scene, (sname, frames) in enumerate(scenes.items()):
        stoks = [_tok() for _ in frames]
        T["scene"].append({"token": _tok(), "name": sname, "description": "fixture", "log_token": log,
                           "nbr_samples": len(frames), "first_sample_token": stoks[0], "last_sample_token": stoks[-1]})
        for k, f in enumerate(frames):
            ts = int(1_532_402_927_000_000 + 500_000 * (k + 100 * n_scene))
            T["sample"].append({"token": stoks[k], "timestamp": ts, "scene_token": T["scene"][-1]["token"],
                                "prev": stoks[k - 1] if k else "", "next": stoks[k + 1] if k + 1 < len(frames) else ""})
            ego_l = f.pose @ np.linalg.inv(lidar_cs)
            ep = _tok()
            T["ego_pose"].append({"token": ep, "timestamp": ts, **_pose_rec(ego_l)})
            sd = _tok()
            fn = f"samples/LIDAR_TOP/n015-fixture__LIDAR_TOP__{ts}.pcd.bin"
            (root / fn).parent.mkdir(parents=True, exist_ok=True)
            np.concatenate([f.points, f.features[:, :2]], 1).astype("<f4").tofile(root / fn)
            T["sample_data"].append({"token": sd, "sample_token": stoks[k], "ego_pose_token": ep,
                                     "calibrated_sensor_token": lidar_cs_tok, "filename": fn, "fileformat": "pcd",
                                     "width": 0, "height": 0, "timestamp": ts, "is_key_frame": True, "next": "",
                                     "prev": ""})
            seg = f"lidarseg/{version}/{sd}_lidarseg.bin"
            (root / seg).parent.mkdir(parents=True, exist_ok=True)
            _map(TO_NUSC_RAW, f.labels).astype(np.uint8).tofile(root / seg)
            T["lidarseg"].append({"token": sd, "sample_data_token": sd, "filename": seg})
            pan = f"panoptic/{version}/{sd}_panoptic.npz"  # Panoptic-nuScenes: category * 1000 + instance
            (root / pan).parent.mkdir(parents=True, exist_ok=True)
            raw = _map(TO_NUSC_RAW, f.labels).astype(np.int64)
            inst = np.where(np.isin(f.labels, (8, 9, 10, 11)), f.instances % 1000, 0)  # embedded things only
            np.savez_compressed(root / pan, data=(raw * 1000 + inst).astype(np.uint16))
            T["panoptic"].append({"token": sd, "sample_data_token": sd, "filename": pan})
            tokens[(sname, k)] = sd
            for b in range(len(f.boxes) if f.boxes is not None else 0):
                _annotate(T, last_ann, sname, stoks[k], f, b)
            move = transform([camera_motion, 0.05, 0.0], [1, 0, 0, 0])
            ego_c = ego_l @ move
            for cam in f.cameras:
                cs = np.linalg.inv(ego_c) @ ego_l @ lidar_cs @ np.linalg.inv(cam.T_cam_lidar)  # camera -> ego
                cs_tok, ep_c, sd_c = _tok(), _tok(), _tok()
                T["calibrated_sensor"].append({"token": cs_tok, "sensor_token": sensor(cam.name, "camera"),
                                               **_pose_rec(cs), "camera_intrinsic": cam.K.tolist()})
                T["ego_pose"].append({"token": ep_c, "timestamp": ts + 10, **_pose_rec(ego_c)})
                fn_c = f"samples/{cam.name}/n015-fixture__{cam.name}__{ts + 10}.jpg"
                (root / fn_c).parent.mkdir(parents=True, exist_ok=True)
                ok, buf = cv2.imencode(".jpg", cv2.cvtColor(cam.image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 100])
                (root / fn_c).write_bytes(buf.tobytes())
                T["sample_data"].append({"token": sd_c, "sample_token": stoks[k], "ego_pose_token": ep_c,
                                         "calibrated_sensor_token": cs_tok, "filename": fn_c, "fileformat": "jpg",
                                         "width": cam.image.shape[1], "height": cam.image.shape[0],
                                         "timestamp": ts + 10, "is_key_frame": True, "next": "", "prev": ""})
    for name, rows in T.items():
        (tdir / f"{name}.json").write_text(json.dumps(rows))
    return tokens


KITTI_CAM2_SHIFT = np.array([0.06, -0.0003, 0.0027])  # camera 2 relative to camera 0 (rectified), metres


def write_kitti(root, seq: str, frames, with_labels=True, with_images=True):
    """One sequence in the SemanticKITTI layout. Tr and P2 are solved so that P2 @ Tr reproduces
    each frame's camera; poses.txt holds camera-0 poses (LiDAR pose = inv(Tr) P Tr)."""
    d = Path(root) / "sequences" / seq
    (d / "velodyne").mkdir(parents=True, exist_ok=True)
    cam = frames[0].cameras[0]
    shift = np.eye(4)
    shift[:3, 3] = KITTI_CAM2_SHIFT
    Tr = np.linalg.inv(shift) @ cam.T_cam_lidar
    P2 = cam.K @ np.c_[np.eye(3), KITTI_CAM2_SHIFT]
    P0 = cam.K @ np.c_[np.eye(3), np.zeros(3)]
    fmt = lambda m: " ".join(f"{v:.12e}" for v in np.asarray(m).ravel()[:12])  # noqa: E731
    (d / "calib.txt").write_text(f"P0: {fmt(P0)}\nP1: {fmt(P0)}\nP2: {fmt(P2)}\nP3: {fmt(P2)}\nTr: {fmt(Tr[:3])}\n")
    poses = [Tr @ f.pose @ np.linalg.inv(Tr) for f in frames]
    (d / "poses.txt").write_text("".join(fmt(P[:3]) + "\n" for P in poses))
    if with_labels:
        (d / "labels").mkdir(exist_ok=True)
    if with_images:
        (d / "image_2").mkdir(exist_ok=True)
    for k, f in enumerate(frames):
        np.concatenate([f.points, f.features[:, :1]], 1).astype("<f4").tofile(d / "velodyne" / f"{k:06d}.bin")
        if with_labels:
            raw = _map(TO_KITTI_RAW, f.labels).astype(np.uint32) | (f.instances.astype(np.uint32) << 16)
            raw.astype("<u4").tofile(d / "labels" / f"{k:06d}.label")
        if with_images:
            cv2.imwrite(str(d / "image_2" / f"{k:06d}.png"), cv2.cvtColor(f.cameras[0].image, cv2.COLOR_RGB2BGR))
    return Tr


def waymo_grid(profile):
    """(inclinations top row first, extrinsic) so that a synthetic scan of `profile` falls on the
    range-image grid exactly: Waymo's column j looks at azimuth pi - (2j + 1) pi / W - corr in the
    sensor frame, the synthetic ray k at 2 pi k / W; corr = -pi + pi / W aligns them (j = W-1-k)."""
    W = profile.azimuth_steps
    corr = -np.pi + np.pi / W
    E = np.eye(4)
    E[:3, :3] = [[np.cos(corr), -np.sin(corr), 0], [np.sin(corr), np.cos(corr), 0], [0, 0, 1]]
    E[:3, 3] = [1.43, 0.0, 2.184]
    return profile.elevations()[::-1], E


def write_waymo(root, split_dir: str, ctx: str, frames, profile, labelled=True, cameras=True):
    """One segment of Waymo v2 parquet from synthetic waymo_like frames (LiDAR frame = sensor)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from largead_jax.data.readers import waymo as W

    root = Path(root) / split_dir
    inc_top, E = waymo_grid(profile)
    H, Wd = profile.beams, profile.azimuth_steps
    rows = {k: [] for k in ("lidar", "seg", "pose", "img")}
    for k, f in enumerate(frames):
        ts = 1_550_000_000_000_000 + 100_000 * k
        p = f.points.astype(np.float64)
        r = np.linalg.norm(p, axis=1)
        el = np.arcsin(p[:, 2] / r)
        az = np.mod(np.arctan2(p[:, 1], p[:, 0]), 2 * np.pi)
        beam = np.argmin(np.abs(el[:, None] - profile.elevations()[None]), axis=1)
        kk = np.round(az / (2 * np.pi / Wd)).astype(int) % Wd
        row, col = H - 1 - beam, Wd - 1 - kk
        ri = np.zeros((H, Wd, 4), np.float32)
        ri[row, col, 0] = r
        ri[row, col, 1] = np.arctanh(np.clip(f.features[:, 0], -0.999999, 0.999999))
        ri[row, col, 2] = f.features[:, 1]
        rows["lidar"].append({W.SEG: ctx, W.TS: ts, W.LASER: W.TOP, f"{W.LIDAR_RI}.values": ri.ravel().tolist(),
                              f"{W.LIDAR_RI}.shape": [H, Wd, 4]})
        if labelled:
            li = np.zeros((H, Wd, 2), np.int32)
            li[row, col, 0] = f.instances
            li[row, col, 1] = _map(TO_WAYMO, f.labels)
            rows["seg"].append({W.SEG: ctx, W.TS: ts, W.LASER: W.TOP, f"{W.SEG_RI}.values": li.ravel().tolist(),
                                f"{W.SEG_RI}.shape": [H, Wd, 2]})
        rows["pose"].append({W.SEG: ctx, W.TS: ts, W.POSE: (f.pose @ np.linalg.inv(E)).ravel().tolist()})
        for cn, cam in enumerate(f.cameras, start=1):
            ok, buf = cv2.imencode(".jpg", cv2.cvtColor(cam.image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 100])
            rows["img"].append({W.SEG: ctx, W.TS: ts, W.CAM: cn, W.IMAGE: buf.tobytes()})
    cal = {W.SEG: [ctx], W.LASER: [W.TOP], f"{W.CALIB}.extrinsic.transform": [E.ravel().tolist()],
           f"{W.CALIB}.beam_inclination.values": [inc_top[::-1].tolist()],
           f"{W.CALIB}.beam_inclination.min": [float(inc_top.min())],
           f"{W.CALIB}.beam_inclination.max": [float(inc_top.max())]}
    tables = {"lidar": rows["lidar"], "lidar_segmentation": rows["seg"], "vehicle_pose": rows["pose"]}
    if cameras:
        tables["camera_image"] = rows["img"]
        cc = []
        for cn, cam in enumerate(frames[0].cameras, start=1):
            # vehicle <- Waymo camera = vehicle <- lidar-sensor @ sensor <- OpenCV camera @ OpenCV <- Waymo
            Ec = E @ np.linalg.inv(cam.T_cam_lidar) @ W.CV_FROM_WAYMO
            cc.append({W.SEG: ctx, W.CAM: cn, f"{W.CCAL}.extrinsic.transform": Ec.ravel().tolist(),
                       f"{W.CCAL}.width": cam.image.shape[1], f"{W.CCAL}.height": cam.image.shape[0],
                       f"{W.CCAL}.intrinsic.f_u": cam.K[0, 0], f"{W.CCAL}.intrinsic.f_v": cam.K[1, 1],
                       f"{W.CCAL}.intrinsic.c_u": cam.K[0, 2], f"{W.CCAL}.intrinsic.c_v": cam.K[1, 2],
                       **{f"{W.CCAL}.intrinsic.{k}": 0.0 for k in ("k1", "k2", "p1", "p2", "k3")}})
        tables["camera_calibration"] = cc
    per_frame = {"lidar": 1, "lidar_segmentation": 1, "camera_image": max(1, len(frames[0].cameras))}
    for comp, recs in tables.items():
        if recs:  # per-frame components in row groups of one frame
            (root / comp).mkdir(parents=True, exist_ok=True)
            pq.write_table(pa.Table.from_pylist(recs), root / comp / f"{ctx}.parquet",
                           row_group_size=per_frame.get(comp, len(recs)))
    (root / "lidar_calibration").mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pydict(cal), root / "lidar_calibration" / f"{ctx}.parquet")
    return E
