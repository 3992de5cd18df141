import numpy as np

from largead_jax.data.projection import perturb_extrinsics, project_frame, project_points


def _quat_to_R(q):
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def test_projection_matches_hand_computed_pixels():
    # identity extrinsics: camera frame == LiDAR frame; K of nuScenes CAM_FRONT
    K = np.array([[1266.4172, 0, 816.267], [0, 1266.4172, 491.507], [0, 0, 1]])
    T = np.eye(4)
    pts = np.array([[0.0, 0.0, 10.0],      # principal point
                    [2.0, -1.0, 5.0],       # u = 1266.4172*0.4+816.267, v = -1266.4172*0.2+491.507
                    [0.0, 0.0, 0.5],        # depth < 1 m: dropped
                    [0.0, 0.0, -10.0],      # behind: dropped
                    [100.0, 0.0, 10.0]])    # outside the image: dropped
    idx, pix, uv, depth = project_points(pts, K, T, (900, 1600))
    assert idx.tolist() == [0, 1]
    np.testing.assert_allclose(uv[0], [816.267, 491.507])
    np.testing.assert_allclose(uv[1], [1266.4172 * 0.4 + 816.267, -1266.4172 * 0.2 + 491.507])
    assert pix[1].tolist() == [int(round(-1266.4172 * 0.2 + 491.507)), int(round(1266.4172 * 0.4 + 816.267))]
    np.testing.assert_allclose(depth, [10.0, 5.0])


def test_projection_with_real_nuscenes_calibration():
    # n015 log: lidar->ego and cam->ego; no ego motion, so T_cam_lidar = inv(T_ego_cam) @ T_ego_lidar
    T_el = np.eye(4)
    T_el[:3, :3] = _quat_to_R([0.70780, -0.00649, 0.01065, -0.70631])
    T_el[:3, 3] = [0.943713, 0, 1.84023]
    T_ec = np.eye(4)
    T_ec[:3, :3] = _quat_to_R([0.49980, -0.50303, 0.49978, -0.49737])
    T_ec[:3, 3] = [1.70079, 0.01595, 1.51096]
    T = np.linalg.inv(T_ec) @ T_el
    K = np.array([[1266.4172, 0, 816.267], [0, 1266.4172, 491.507], [0, 0, 1]])
    # a point 20 m ahead of the ego at camera height: LiDAR frame has x right, y forward
    p_ego = np.array([1.70079 + 20.0, 0.01595, 1.51096, 1.0])
    p_lidar = (np.linalg.inv(T_el) @ p_ego)[:3]
    idx, pix, uv, depth = project_points(p_lidar[None], K, T, (900, 1600))
    # the camera looks along ego x: a point straight ahead lands near the principal point
    assert idx.tolist() == [0]
    np.testing.assert_allclose(depth, [20.0], atol=0.05)
    assert abs(uv[0, 0] - 816.267) < 15 and abs(uv[0, 1] - 491.507) < 15
    # behind the ego: never matched
    p_back = (np.linalg.inv(T_el) @ np.array([-20.0, 0, 1.5, 1.0]))[:3]
    assert len(project_points(p_back[None], K, T, (900, 1600))[0]) == 0


def test_frame_projection_inside_image_and_in_front(nusc_frames):
    f = nusc_frames[0]
    seen = 0
    for cam, proj in zip(f.cameras, project_frame(f)):
        h, w = cam.hw
        seen += len(proj.point_idx) > 100
        assert (proj.depth > 1.0).all()
        assert (proj.uv[:, 0] > 0).all() and (proj.uv[:, 0] < w - 1).all()
        assert (proj.uv[:, 1] > 0).all() and (proj.uv[:, 1] < h - 1).all()
    assert seen >= 5  # a vehicle parked beside the ego may blind one camera, as in real data


def test_camera_and_lidar_see_the_same_world(nusc_frames):
    """Labels of projected points agree with the camera's semantic buffer at their pixel."""
    f = nusc_frames[0]
    agree, total = 0, 0
    for cam, proj in zip(f.cameras, project_frame(f)):
        lab = f.labels[proj.point_idx]
        buf = cam.semantic[proj.pixels[:, 0], proj.pixels[:, 1]]
        agree += int((lab == buf).sum())
        total += len(lab)
    # cameras sit 0.3-1 m from the LiDAR: parallax occludes a few points, nothing more
    assert agree / total > 0.9


def test_extrinsic_perturbation_magnitude():
    rng = np.random.default_rng(0)
    T = np.eye(4)
    for pct, deg, m in [(1, 0.1, 0.01), (10, 1.0, 0.1)]:
        P = perturb_extrinsics(T, pct, rng)
        angle = np.degrees(np.arccos(np.clip((np.trace(P[:3, :3]) - 1) / 2, -1, 1)))
        np.testing.assert_allclose(angle, deg, rtol=1e-6)
        np.testing.assert_allclose(np.linalg.norm(P[:3, 3]), m, rtol=1e-6)
    np.testing.assert_allclose(perturb_extrinsics(T, 0, rng), T)
