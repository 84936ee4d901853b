"""The compaction stage (jaxballast/scenes/_compact.py): a settled 20-grain bed vibrated by its
base, then at rest. Units: m, s."""

import math

import numpy as np
import pytest

import jaxballast as jb
from jaxballast.scenes import Compaction, FillSpec, Vibration, compact, fill, fill_scene

VERTICAL = Vibration(bodies=(0,), amplitude=(0.0, 0.5e-3), frequency=35.0, duration=0.3,
                     ramp=0.05)  # fmt: skip  # Gamma = 2.5


@pytest.fixture(scope="module")
def bed():
    """Twenty grains poured into a box and settled (the fill of tests/test_fill.py: the same
    program, loaded from the session's compilation cache when that module compiled it, run
    at the stable step: a bed to shake, not an accuracy test)."""
    scene, state, _ = fill_scene(FillSpec(n_grains=20, seed=2))
    run = fill(scene, state, t_max=2.0, n_saves=10, accuracy="stable")
    assert bool(run.solution.settled)
    return run.scene, run.final


@pytest.fixture(scope="module")
def shaken(bed):
    scene, state = bed
    return scene, state, compact(scene, state, VERTICAL, rest=1.0, accuracy="stable", n_saves=40)


def test_the_base_shakes_the_bed_and_it_settles_with_the_base_back_at_rest(shaken):
    scene, state, out = shaken
    run = out.run
    t0, sol = float(state.t), out.run.solution
    assert isinstance(out, Compaction) and int(sol.status) == 0
    assert bool(sol.settled) and float(run.final.t) >= t0 + VERTICAL.duration
    # the motion is over: every boundary at its reference pose, at rest
    q_b, v_b = run.scene.motion(run.final.t)
    np.testing.assert_array_equal(np.asarray(q_b), np.asarray(scene.motion.pose0))
    np.testing.assert_array_equal(np.asarray(v_b), 0.0)
    # the grains were shaken: speeds during the vibration reach the base's peak speed A w
    ts, speed = np.asarray(sol.ts), np.asarray(sol.series["max_speed"])
    reached = np.isfinite(ts)  # saves after the settle stop are not reached (inf)
    during = reached & (ts < t0 + VERTICAL.duration)
    after = reached & (ts > t0 + VERTICAL.duration + 0.05)
    peak = VERTICAL.amplitude[1] * 2 * math.pi * VERTICAL.frequency
    assert np.max(speed[during]) > 0.5 * peak, speed[during]
    # after it, the grains calm down: the saves after the ramp-down (if the settle stop came
    # late enough to reach one) and the final state are slower than the base's peak speed
    assert np.all(speed[after] < peak), speed[after]
    final_speed = np.hypot(np.asarray(run.final.v)[:, 0], np.asarray(run.final.v)[:, 1])
    assert np.max(final_speed) < 0.5 * peak, final_speed
    # nobody left the box; the bed did not loosen (a poured bed settles when shaken)
    x0, y0, x1, _ = jb.metrics.container(scene)
    q = np.asarray(run.final.q)
    assert np.all((q[:, 0] > x0) & (q[:, 0] < x1) & (q[:, 1] > y0))
    # measured: settlement 3.8 mm, porosity 0.280 -> 0.254 (a poured bed compacts when shaken)
    assert out.settlement > 5e-4, out.settlement
    drop = out.porosity_before - out.porosity_after
    assert drop > 0.005, (out.porosity_before, out.porosity_after)


def test_peak_acceleration_ratio():
    assert VERTICAL.peak_acceleration == pytest.approx(0.5e-3 * (2 * math.pi * 35.0) ** 2 / 9.81)


def test_a_vibrations_harmonics_shape_the_boundarys_waveform_and_its_peak_acceleration():
    """Harmonics (S_x, S_y, C_x, C_y) on the vibrating bodies only, the peak acceleration
    the largest |x''| / g over a period (against a finer sampling of the closed form), and a
    later vibration without harmonics removes them."""
    from jaxballast.scenes import vibrated_scene

    scene, _, _ = fill_scene(FillSpec(n_grains=3, seed=1))
    wave = ((0.0, 2e-4, 1e-4, 0.0), (0.0, 0.0, 0.0, -1e-4))
    v = Vibration(amplitude=(0.0, 5e-4), frequency=30.0, duration=0.2, ramp=0.0, harmonics=wave)
    shaken = vibrated_scene(scene, v, 0.1)
    sine, cosine = np.asarray(shaken.motion.harmonic_sin), np.asarray(shaken.motion.harmonic_cos)
    assert sine.shape == cosine.shape == (3, 2, 3)
    np.testing.assert_array_equal(sine[0, :, :2], [[0.0, 2e-4], [0.0, 0.0]])
    np.testing.assert_array_equal(cosine[0, :, :2], [[1e-4, 0.0], [0.0, -1e-4]])
    assert not np.any(sine[1:]) and not np.any(cosine[1:]) and not np.any(sine[..., 2])
    t = np.linspace(0.0, 1 / 30.0, 200001)
    w = 2 * np.pi * 30.0
    ay = -(w**2) * (5e-4 * np.sin(w * t) + 2e-4 * np.sin(w * t)) + 4 * w**2 * 1e-4 * np.cos(
        2 * w * t
    )
    ax = -(w**2) * 1e-4 * np.cos(w * t)
    expect = max(np.abs(ay).max(), np.abs(ax).max()) / 9.81
    assert v.peak_acceleration == pytest.approx(expect, rel=1e-5)
    assert v.peak_acceleration > Vibration(amplitude=(0.0, 5e-4), frequency=30.0).peak_acceleration
    plain = vibrated_scene(shaken, VERTICAL, 0.5)
    assert plain.motion.harmonic_sin is None


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(harmonics=((1e-4, 0.0),)), r"Vibration\.harmonics must be a list of \(S_x"),
        (dict(harmonics=((0.0, 0.0, 0.0, math.inf),)), r"Vibration\.harmonics"),
        (dict(harmonics=1e-4), r"Vibration\.harmonics"),
        (dict(amplitude=(0.0, 0.0)), r"Vibration\.amplitude must be >= 0 \(m\) and not both 0"),
        (dict(amplitude=(-1e-3, 1e-3)), r"Vibration\.amplitude"),
        (dict(amplitude=(1e-3,)), r"Vibration\.amplitude must be two finite numbers"),
        (dict(frequency=0.0), r"Vibration\.frequency must be > 0"),
        (dict(duration=0.2, ramp=0.15), r"Vibration\.ramp must be in \[0, duration / 2\]"),
        (dict(bodies=(0, 0)), r"Vibration\.bodies must not repeat"),
        (dict(bodies=(-1,)), r"Vibration\.bodies must be boundary indices >= 0"),
        (dict(phase=(0.0, math.nan)), r"Vibration\.phase"),
    ],
)
def test_bad_vibrations_name_the_field(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Vibration(**kwargs)


def test_compact_checks_its_arguments_before_any_work():
    scene, state, _ = fill_scene(FillSpec(n_grains=3, seed=1))
    with pytest.raises(ValueError, match=r"Vibration\.bodies must be boundary indices < 3"):
        compact(scene, state, Vibration(bodies=(3,)))
    with pytest.raises(ValueError, match="rest must be > 0"):
        compact(scene, state, VERTICAL, rest=0.0)
    with pytest.raises(ValueError, match="vibration must be a Vibration"):
        compact(scene, state, {"frequency": 35.0})
    walls = jb.box_polygons(0.3, 0.2, 0.02)
    bare, q0 = jb.make_scene([np.array([[0.1, 0.01], [0.14, 0.01], [0.12, 0.04]])], walls)
    with pytest.raises(ValueError, match="needs a container"):
        compact(bare, jb.initial_state(bare, q0), VERTICAL)
