import numpy as np
import pytest

from largead_jax.data import load_source
from largead_jax.data.synthetic import classes as C
from largead_jax.data.synthetic.profiles import PROFILES
from largead_jax.data.synthetic.raycast import BOX, CYLINDER, ELLIPSOID, Primitives, cast


def _frame(profile, i=0, seed=1, cameras=False):
    return load_source(f"synthetic:{profile}", num_scenes=1, frames_per_scene=3, seed=seed, cameras=cameras)[i]


def test_deterministic_per_seed():
    a, b = _frame("kitti_like", cameras=True), _frame("kitti_like", cameras=True)
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.features, b.features)
    np.testing.assert_array_equal(a.cameras[0].image, b.cameras[0].image)
    c = _frame("kitti_like", seed=2)
    assert a.points.shape != c.points.shape or not np.array_equal(a.points, c.points)


def test_splits_are_different_scenes():
    tr = load_source("synthetic:nuscenes_like", split="train", num_scenes=1, frames_per_scene=1, cameras=False)[0]
    va = load_source("synthetic:nuscenes_like", split="val", num_scenes=1, frames_per_scene=1, cameras=False)[0]
    assert not np.array_equal(tr.points[:100], va.points[:100])


@pytest.mark.parametrize("name", sorted(PROFILES))
def test_profile_beams_field_and_intensity(name):
    prof = PROFILES[name]
    f = _frame(name)
    elev = np.degrees(np.arctan2(f.points[:, 2], np.hypot(f.points[:, 0], f.points[:, 1])))
    # range noise acts along the ray, so every point keeps its beam's elevation exactly
    far = np.ones(f.num_points, bool)
    assert elev.min() > prof.elev_min_deg - 0.01 and elev.max() < prof.elev_max_deg + 0.01
    spacing = (prof.elev_max_deg - prof.elev_min_deg) / (prof.beams - 1)
    beam = np.rint((elev[far] - prof.elev_min_deg) / spacing)
    np.testing.assert_allclose(elev, prof.elev_min_deg + beam * spacing, atol=0.01)
    assert len(np.unique(beam)) >= prof.beams - 2  # the top beams may see nothing but sky
    assert beam.max() <= prof.beams - 1
    inten = f.features[:, 0]
    if prof.intensity == "uint8":
        assert inten.min() >= 0 and inten.max() <= 255 and inten.max() > 100
        np.testing.assert_array_equal(inten, np.round(inten))
        ring = f.features[:, 1]
        assert ring.min() >= 0 and ring.max() <= prof.beams - 1
        np.testing.assert_array_equal(ring[far], beam)  # ring = beam index, lowest first
    elif prof.intensity == "unit":
        assert inten.min() >= 0 and inten.max() <= 1 and f.features.shape[1] == 1
    else:
        assert inten.min() >= 0 and inten.max() < 1  # tanh-squashed
        assert f.feature_names == ("intensity", "elongation")
    assert len(f.cameras) == 0


def test_camera_layouts():
    assert [c.name for c in PROFILES["nuscenes_like"].cameras][0] == "CAM_FRONT"
    assert len(PROFILES["nuscenes_like"].cameras) == 6
    assert len(PROFILES["kitti_like"].cameras) == 1
    assert len(PROFILES["waymo_like"].cameras) == 5
    f = _frame("waymo_like", cameras=True)
    assert len(f.cameras) == 5 and all(c.image.dtype == np.uint8 for c in f.cameras)


def test_content_classes_and_instances():
    f = _frame("kitti_like")
    present = set(np.unique(f.labels).tolist())
    assert {C.ROAD, C.SIDEWALK, C.TERRAIN, C.BUILDING, C.VEGETATION, C.CAR} <= present
    assert C.IGNORE_INDEX not in present
    things = np.isin(f.labels, C.THING_CLASSES)
    assert (f.instances[things] > 0).all() and (f.instances[~things] == 0).all()


def test_moving_objects_move_and_ego_moves():
    src = load_source("synthetic:kitti_like", num_scenes=1, frames_per_scene=6, seed=4, cameras=False)
    scene = src.scene(0)
    moving = np.linalg.norm(scene.prims.velocity, axis=1) > 0.5
    assert moving.sum() >= 4
    f0, f5 = src[0], src[5]
    assert np.linalg.norm(f5.pose[:3, 3] - f0.pose[:3, 3]) > 2.0
    assert f5.timestamp - f0.timestamp == pytest.approx(5 * src.profile.dt)


def test_ray_primitive_intersections_against_closed_form():
    prims = Primitives(center=np.array([[10.0, 0, 0], [0, 10.0, 0], [0, -10.0, 0]]), yaw=np.array([np.pi / 4, 0, 0]),
                       half=np.array([[1.0, 1, 1], [2.0, 2, 2], [1.0, 1, 3]]),
                       shape=np.array([BOX, ELLIPSOID, CYLINDER]), cls=np.array([1, 2, 3]), inst=np.zeros(3, int),
                       color=np.zeros((3, 3)), pattern=np.zeros(3, int), velocity=np.zeros((3, 3)))
    dirs = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0], [0, 0, 1.0]])
    allr = np.arange(4)
    h = cast(prims, np.array([0.0, 0, 0]), dirs, [allr, allr, allr], max_range=100, ground_z=-50)
    # box rotated 45 deg: the ray meets its edge at 10 - sqrt(2)
    np.testing.assert_allclose(h.t[:3], [10 - np.sqrt(2), 8.0, 9.0])
    assert h.obj.tolist() == [0, 1, 2, -2]
    np.testing.assert_allclose(h.normal[1], [0, -1, 0], atol=1e-9)
    np.testing.assert_allclose(h.normal[2], [0, 1, 0], atol=1e-9)


def test_boxes_hold_their_instances_and_move_with_them():
    src = load_source("synthetic:nuscenes_like", num_scenes=1, frames_per_scene=2, seed=3, cameras=False)
    f0, f1 = src[0], src[1]
    b = f1.boxes
    assert len(b) > 5 and set(np.unique(b.cls)) <= set(C.THING_CLASSES)
    assert set(b.instance) == set(np.unique(f1.instances[f1.instances > 0]))  # a box per instance with points
    for j in range(len(b)):
        p = f1.points[f1.instances == b.instance[j]].astype(np.float64) - b.center[j]
        c, s = np.cos(b.yaw[j]), np.sin(b.yaw[j])
        loc = p @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        inside = (np.abs(loc[:, [1, 0, 2]]) <= b.size[j] / 2 + 0.05).all(1)  # w across, l along, h up
        assert inside.mean() > 0.95, (j, inside.mean())
    # a box seen in both frames: its global displacement over dt is its velocity (moving objects)
    g0 = {i: f0.pose[:3, :3] @ c + f0.pose[:3, 3] for i, c in zip(f0.boxes.instance, f0.boxes.center)}
    dt = f1.timestamp - f0.timestamp
    yaw1 = np.arctan2(f1.pose[1, 0], f1.pose[0, 0])
    R = np.array([[np.cos(yaw1), -np.sin(yaw1)], [np.sin(yaw1), np.cos(yaw1)]])
    moving = [j for j in range(len(b)) if np.linalg.norm(b.velocity[j]) > 1 and b.instance[j] in g0]
    assert moving
    for j in moving:
        g1 = f1.pose[:3, :3] @ b.center[j] + f1.pose[:3, 3]
        np.testing.assert_allclose((g1 - g0[b.instance[j]])[:2] / dt, R @ b.velocity[j], atol=0.05)


def test_embedded_sweeps_are_the_earlier_frames_in_this_frames_lidar_frame():
    from largead_jax.data import load_source

    one = load_source("synthetic:nuscenes_like", num_scenes=1, frames_per_scene=3, cameras=False)
    three = load_source("synthetic:nuscenes_like", num_scenes=1, frames_per_scene=3, cameras=False, sweeps=3)
    f, key, prev, first = three[2], one[2], one[1], one[0]
    assert f.feature_names == key.feature_names + ("time_lag",)
    n0, n1 = len(key.points), len(prev.points)
    assert len(f.points) == n0 + n1 + len(first.points)
    np.testing.assert_array_equal(f.points[:n0], key.points)                  # the frame itself first, unchanged
    np.testing.assert_array_equal(f.labels[:n0], key.labels)
    # frame 1's scan, as frame 1 draws it, through world coordinates into frame 2's LiDAR frame
    T = np.linalg.inv(key.pose) @ prev.pose
    np.testing.assert_allclose(f.points[n0:n0 + n1], prev.points @ T[:3, :3].T + T[:3, 3], atol=1e-4)
    np.testing.assert_allclose(f.features[:, -1], np.r_[np.zeros(n0), np.full(n1, key.timestamp - prev.timestamp),
                                                      np.full(len(first.points), key.timestamp - first.timestamp)])
    assert (f.labels[n0:] == 0).all() and (f.instances[n0:] == 0).all()
    assert len(three[0].points) == len(first.points)                          # nothing before the first frame
