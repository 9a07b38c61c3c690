import numpy as np
import pytest

from reloc.geometry import Pose, rotation_error_deg, rotvec_to_quat
from reloc.stream.pose_filter import FilterConfig, Motion, PoseFilter, typical_motion

FPS = 30.0


def true_walk(n: int = 90, speed: float = 1.0, turn_deg_s: float = 40.0) -> list[Pose]:
    """Constant-velocity walk along x while turning about z."""
    poses = []
    for i in range(n):
        t = i / FPS
        poses.append(Pose([speed * t, 0.2 * t, 1.0], rotvec_to_quat([0.0, 0.0, np.radians(turn_deg_s) * t])))
    return poses


def noisy(poses: list[Pose], pos_std: float, rot_std_deg: float, seed: int = 0) -> list[Pose]:
    rng = np.random.default_rng(seed)
    out = []
    for p in poses:
        dq = rotvec_to_quat(rng.normal(0, np.radians(rot_std_deg), 3))
        from reloc.geometry import quat_multiply

        out.append(Pose(p.position + rng.normal(0, pos_std, 3), quat_multiply(p.quaternion, dq)))
    return out


def run(f: PoseFilter, measured: list[Pose], times=None) -> list:
    times = times if times is not None else [i / FPS for i in range(len(measured))]
    return [f.step(m, t) for m, t in zip(measured, times)]


def errors(poses, truth):
    pos = np.array([np.linalg.norm(p.position - t.position) for p, t in zip(poses, truth)])
    rot = np.array([rotation_error_deg(p, t) for p, t in zip(poses, truth)])
    return pos, rot


def config(**kw) -> FilterConfig:
    return FilterConfig.for_scene(10.0, FPS, Motion(1.0, 1.0, 40.0, 40.0), **kw)


def test_for_scene_scales_with_extent_and_frame_rate():
    small, big = FilterConfig.for_scene(2.0, 30.0), FilterConfig.for_scene(200.0, 10.0)
    assert big.position_measurement_std == pytest.approx(100 * small.position_measurement_std)
    assert big.position_acceleration_std == pytest.approx(100 * small.position_acceleration_std)
    assert big.frame_interval_s == pytest.approx(0.1)
    assert FilterConfig.for_scene(2.0, 30.0, gate=5.0).gate == 5.0  # overridable
    with pytest.raises(ValueError):
        FilterConfig.for_scene(0.0, 30.0)


def test_typical_motion_from_an_ordered_training_walk():
    walk = true_walk(60, speed=1.5, turn_deg_s=20.0)
    m = typical_motion(np.array([p.position for p in walk]), np.array([p.quaternion for p in walk]), 10.0, FPS)
    assert m.speed == pytest.approx(np.hypot(1.5, 0.2), rel=1e-6)
    assert m.angular_speed_deg == pytest.approx(20.0, rel=1e-3)
    assert m.acceleration == pytest.approx(0.01 * 10.0)  # a straight walk: the lower bound
    shaky = np.array([p.position for p in walk]) + np.random.default_rng(0).normal(0, 0.01, (60, 3))
    assert typical_motion(shaky, np.array([p.quaternion for p in walk]), 10.0, FPS).acceleration > 0.01 * FPS**2
    assert typical_motion(None, None, 10.0, FPS).speed == pytest.approx(FilterConfig.SPEED_PER_EXTENT * 10.0)


def test_filter_reduces_noise_and_jitter_on_a_smooth_walk():
    truth = true_walk()
    measured = noisy(truth, pos_std=0.3, rot_std_deg=5.0)
    out = [s.pose for s in run(PoseFilter(config(position_measurement_std=0.3, rotation_measurement_std_deg=5.0)),
                               measured)]
    raw_pos, raw_rot = errors(measured[20:], truth[20:])
    f_pos, f_rot = errors(out[20:], truth[20:])  # after the start-up transient
    assert np.median(f_pos) < 0.6 * np.median(raw_pos)
    assert np.median(f_rot) < 0.7 * np.median(raw_rot)
    jitter = lambda ps: np.median(np.linalg.norm(
        np.diff([p.position for p in ps], axis=0) - np.diff([t.position for t in truth], axis=0), axis=1))
    assert jitter(out) < 0.5 * jitter(measured)


def test_orientation_is_filtered_on_the_manifold_across_the_quaternion_sign_flip():
    # A turn through 180° (where q and -q swap hemispheres) measured with random quaternion signs.
    truth = true_walk(120, turn_deg_s=120.0)
    rng = np.random.default_rng(1)
    measured = [Pose(p.position, p.quaternion * rng.choice([-1.0, 1.0])) for p in truth]
    f = PoseFilter(FilterConfig.for_scene(10.0, FPS, Motion(1.0, 1.0, 120.0, 120.0)))
    out = [s.pose for s in run(f, measured)]
    _, rot = errors(out, truth)
    assert rot[30:].max() < 1.0  # once the turn rate is learnt, no jump where the sign flips
    assert rot.max() < 5.0
    assert all(abs(np.linalg.norm(p.quaternion) - 1) < 1e-9 for p in out)


def test_a_single_wild_prediction_is_damped_not_followed():
    truth = true_walk(60)
    measured = noisy(truth, 0.05, 1.0)
    wild = 40
    measured[wild] = Pose(measured[wild].position + [5.0, -4.0, 3.0], rotvec_to_quat([0.0, 2.5, 0.0]))
    steps = run(PoseFilter(config(position_measurement_std=0.05, rotation_measurement_std_deg=1.0)), measured)
    assert steps[wild].status == "damped"
    pos, rot = errors([steps[wild].pose], [truth[wild]])
    assert pos[0] < 0.3 and rot[0] < 5.0
    assert steps[wild + 1].status == "update"


def test_restarts_after_consecutive_rejections_and_after_a_gap():
    truth = true_walk(40)
    measured = noisy(truth, 0.05, 1.0)
    jumped = [Pose(p.position + [8.0, 0, 0], p.quaternion) for p in measured[20:]]  # the map was wrong
    f = PoseFilter(config(position_measurement_std=0.05, max_rejections=3))
    statuses = [s.status for s in run(f, measured[:20] + jumped)]
    assert statuses[0] == "start"
    assert statuses[20:23] == ["partial"] * 3  # position damped, orientation accepted
    assert statuses[23] == "start"  # gave up on the old track
    after = f.pose()
    assert np.linalg.norm(after.position - jumped[-1].position) < 1.0

    g = PoseFilter(config())
    times = [i / FPS for i in range(10)] + [5.0 + i / FPS for i in range(10)]  # 5 s without frames
    statuses = [s.status for s in run(g, measured[:20], times)]
    assert statuses[0] == "start" and statuses[10] == "start" and statuses.count("start") == 2
