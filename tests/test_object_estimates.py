"""Objects located by the per-frame estimate from projected corners (fidex_graph/solve/objects.py)."""

import gtsam
import numpy as np

from corner_scenes import corner_frame
from fidex_graph.graph.config import EstimatorConfig
from fidex_graph.model.objects import load_object, standing_pose
from fidex_graph.solve.estimator import estimate_frame
from fidex_graph.synthetic.scenes import project_object_corners
from fidex_graph.vision.board_observation import group_by_object
from fidex_graph.vision.detection import MarkerDetection


def on_the_table(robot, spec, rng):
    """The object resting on the mounting plane near the middle of the arm's reach, turned at random."""
    xy = robot.facts.base_p_workspace[:2] + rng.uniform(-0.05, 0.05, 2)
    return standing_pose(spec, xy, rng.uniform(-np.pi, np.pi), robot.facts.mounting_plane_z)


def scene_with_objects(robot, seed, noise_px, names=("puck", "cube")):
    """A corner frame of the robot with the objects on the table: (frame, true poses, seen objects)."""
    rng = np.random.default_rng([seed, 40])
    # Zero true offsets: the offset prior (mean 0) then biases nothing, and a noise-free scene is exact.
    frame = corner_frame(robot, seed, noise_px=noise_px, min_markers_per_board=1, offset_scale_rad=0.0)
    specs = [load_object(name) for name in names]
    truth = {spec.name: on_the_table(robot, spec, rng) for spec in specs}
    detections = [MarkerDetection(i, c + rng.normal(scale=noise_px, size=c.shape))
                  for spec in specs for i, c in project_object_corners(
                      spec, truth[spec.name], frame.scene.base_T_camera, frame.scene.camera).items()]
    return frame, truth, group_by_object(specs, detections, frame.scene.camera)


def solve(robot, frame, seen, **config):
    camera = frame.scene.camera
    return estimate_frame(robot.model, frame.observations, camera, (camera.width, camera.height), frame.encoders,
                          EstimatorConfig.for_robot(robot, **config), objects=seen)


def pose_error(estimated, true):
    """(rotation rad, translation m) of true^-1 estimated: the tangent the covariance is in."""
    error = gtsam.Pose3.Logmap(gtsam.Pose3(true).between(gtsam.Pose3(estimated)))
    return error[:3], error[3:]


def test_noise_free_objects_are_recovered_exactly(so100):
    for seed in range(40):
        frame, truth, seen = scene_with_objects(so100, seed, 0.0)
        if len(seen) == 2:
            break
    estimate = solve(so100, frame, seen)
    assert set(estimate.objects) == {"puck", "cube"}
    for name, located in estimate.objects.items():
        rotation, translation = pose_error(located.base_T_object, truth[name])
        assert np.max(np.abs(rotation)) < 1e-6 and np.max(np.abs(translation)) < 1e-6, name
        assert located.markers == sum(len(o.marker_ids) for o in seen[name][1])


def test_object_errors_agree_with_their_sigmas(so100):
    # Normalised errors over many noisy scenes: their spread is about one when the sigmas are honest.
    normalised, cube_seen = [], 0
    for seed in range(60):
        frame, truth, seen = scene_with_objects(so100, seed, 0.3, names=("cube",))
        if "cube" not in seen or sum(len(o.marker_ids) for o in seen["cube"][1]) < 8:
            continue
        located = solve(so100, frame, seen, marker_corner_sigma_px=0.3).objects["cube"]
        error = np.concatenate(pose_error(located.base_T_object, truth["cube"]))
        normalised.append(error / np.sqrt(np.diag(located.covariance)))
        cube_seen += 1
    assert cube_seen >= 15
    spread = np.std(np.array(normalised), axis=0)
    assert np.all(spread > 0.5) and np.all(spread < 1.6), spread


def test_an_object_not_seen_is_absent_and_the_robot_is_unchanged(so100):
    frame, truth, seen = scene_with_objects(so100, 3, 0.2)
    alone = solve(so100, frame, {})
    assert alone.objects == {}
    with_objects = solve(so100, frame, seen)
    for name in so100.model.joint_names:  # another body's corners move the robot's estimate very little
        assert abs(with_objects.joints[name] - alone.joints[name]) < 3 * alone.joint_sigmas[name]


def test_a_wrong_object_marker_is_rejected(so100):
    for seed in range(40):
        frame, truth, seen = scene_with_objects(so100, seed, 0.2, names=("cube",))
        if "cube" in seen and sum(len(o.marker_ids) for o in seen["cube"][1]) >= 8:
            break
    spec, observations = seen["cube"]
    board = max(observations, key=lambda o: len(o.marker_ids))
    wrong = board.marker_ids[0]
    moved = board.pixels.copy()
    moved[0] += 25.0  # one marker 25 px off: a misread or a reflection
    corrupted = [type(board)(board.board, board.marker_ids, board.board_p, moved, board.recovered)
                 if o is board else o for o in observations]
    located = solve(so100, frame, {"cube": (spec, corrupted)}).objects["cube"]
    assert located.rejected_markers == [wrong]
    rotation, translation = pose_error(located.base_T_object, truth["cube"])
    assert np.linalg.norm(translation) < 2e-3


def cube_recording(robot, seed, seconds):
    """A corner recording of the arm with the cube resting in view, moved 3 cm halfway: (recording,
    scene, cube spec, its pose before and after the move)."""
    from fidex_graph.synthetic.recording import corner_recording
    from fidex_graph.synthetic.scenes import sample_scene
    from fidex_graph.synthetic.trajectories import waypoint_trajectory

    rng = np.random.default_rng(seed)
    scene = sample_scene(robot, rng)
    rec = corner_recording(robot, waypoint_trajectory(robot, rng, seconds, 30, seen_by=scene), scene, rng, noise_px=0.3)
    cube = load_object("cube")
    for _ in range(50):  # a resting place in view, before and after the move
        first = on_the_table(robot, cube, rng)
        second = first.copy()
        second[:2, 3] += [0.03, 0.0]
        if all(len(project_object_corners(cube, pose, scene.base_T_camera, rec.camera)) >= 8 for pose in (first, second)):
            return rec, scene, cube, first, second
    raise AssertionError("no resting place in view")


def seen_cube(cube, pose, scene, camera, rng):
    detections = [MarkerDetection(i, c + rng.normal(scale=0.3, size=c.shape)) for i, c in
                  project_object_corners(cube, pose, scene.base_T_camera, camera).items()]
    return group_by_object([cube], detections, camera)


def test_the_batch_shares_each_static_stretch_of_an_object_across_its_frames(so100):
    """fidex smooth's batch: one pose per static stretch, solved with every frame of the recording:
    all the stretch's frames report the same pose, within its sigmas of the truth, with sigmas no
    wider than the causal pass's last frame of the stretch."""
    from fidex_graph.solve.pipeline import ImageObservations
    from fidex_graph.solve.smoothing import EpisodeSmoother, SmoothingOptions

    rec, scene, cube, first, second = cube_recording(so100, 29, 2.0)
    size = (rec.camera.width, rec.camera.height)
    smoother = EpisodeSmoother(so100, rec.camera, size, SmoothingOptions(guided=False),
                               EstimatorConfig.for_robot(so100, marker_corner_sigma_px=0.3), objects=(cube,))
    rng, moved_at, names = np.random.default_rng(3), len(rec.frames) // 2, so100.model.joint_names
    blank = np.zeros((size[1], size[0]), np.uint8)
    for k, f in enumerate(rec.frames):
        seen = seen_cube(cube, first if k < moved_at else second, scene, rec.camera, rng)
        smoother.add(blank, f.stamp, np.array([f.readings[n] for n in names]),
                     ImageObservations([], f.observations, size, 0.0, seen))
    episode = smoother.finish()
    for stretch, truth in ((range(0, moved_at), first), (range(moved_at + 1, len(rec.frames)), second)):
        poses = [episode.estimates[k].objects["cube"] for k in stretch]
        assert len({p.key for p in poses}) == 1  # one variable for the stretch
        located, causal = poses[-1], episode.causal[stretch[-1]].objects["cube"]
        rotation, translation = pose_error(located.base_T_object, truth)
        assert np.all(np.abs(np.concatenate([rotation, translation])) <= 4 * np.sqrt(np.diag(located.covariance)))
        assert np.all(np.diag(located.covariance) <= 1.05 * np.diag(causal.covariance))


def test_the_tracker_holds_a_static_object_and_reacquires_it_when_moved(so100):
    """Objects through the fixed-lag tracker: one pose per static stretch, shared by the frames that
    see it; the cube moved 3 cm halfway starts a new stretch at once; the errors stay within the
    reported sigmas; an object the frame does not see is absent from its estimate."""
    from fidex_graph.graph.config import TrackerConfig
    from fidex_graph.solve.tracker import FixedLagTracker, TrackedFrame

    rec, scene, cube, first, second = cube_recording(so100, 23, 3.0)
    tracker = FixedLagTracker(so100.model, rec.camera, (rec.camera.width, rec.camera.height),
                              EstimatorConfig.for_robot(so100, marker_corner_sigma_px=0.3), TrackerConfig())
    rng, moved_at, errors, hidden_frame = np.random.default_rng(3), len(rec.frames) // 2, {}, len(rec.frames) // 4
    for k, frame in enumerate(rec.frames):
        truth = first if k < moved_at else second
        seen = {} if k == hidden_frame else seen_cube(cube, truth, scene, rec.camera, rng)
        estimate = tracker.update(TrackedFrame(frame.stamp, frame.observations, frame.readings, seen))
        if k == hidden_frame:
            assert "cube" not in estimate.objects
            continue
        located = estimate.objects["cube"]
        errors[k] = np.linalg.norm(located.base_T_object[:3, 3] - truth[:3, 3])
        if k > 10:
            rotation, translation = pose_error(located.base_T_object, truth)
            within = np.abs(np.concatenate([rotation, translation])) <= 4 * np.sqrt(np.diag(located.covariance))
            assert within.all(), (k, rotation, translation, located.sigmas)
    # The stretch's frames pool their corners; the move is taken up in its own frame, not dragged.
    assert errors[moved_at - 1] < 5e-4 and errors[moved_at] < 5e-3 and errors[len(rec.frames) - 1] < 5e-4, errors


def test_objects_are_located_with_the_pose_prior_formulation_too(so100):
    # The robot's boards as one PnP pose each (the released code's way); the objects keep their corners.
    for seed in range(40):
        frame, truth, seen = scene_with_objects(so100, seed, 0.0, names=("cube",))
        if seen:
            break
    located = solve(so100, frame, seen, formulation="pose_priors").objects["cube"]
    rotation, translation = pose_error(located.base_T_object, truth["cube"])
    assert np.max(np.abs(rotation)) < 1e-6 and np.max(np.abs(translation)) < 1e-6
